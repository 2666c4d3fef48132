"""Markdown report of a soak run from `tofu live --report` JSON (tools/soak.sh)."""
import json
import sys

summary = json.load(open(sys.argv[1]))
minutes = sys.argv[2] if len(sys.argv) > 2 else "?"
samples = summary["samples"]
rss = [s["rss_mib"] for s in samples if s["rss_mib"] is not None]
print(f"Soak of {minutes} min: rig `{summary['rig']}`, stopped by {summary['stopped_by']}, "
      f"{summary['seconds']:.0f} s of frames.\n")
print(f"- frame sets: {summary['sets_emitted']} emitted "
      f"({summary['sync']['complete_sets']} complete, {summary['sync']['incomplete_sets']} incomplete), "
      f"{summary['sync']['skipped_sets']} skipped; {summary['sets_reconstructed']} reconstructed, "
      f"{summary['sets_replaced']} replaced by newer sets, {len(summary['failed'])} failed "
      f"(emitted = reconstructed + replaced + failed: "
      f"{summary['sets_emitted'] == summary['sets_reconstructed'] + summary['sets_replaced'] + len(summary['failed'])})")
print(f"- reconstructed per second: {summary['fps']:.3f}; views used: "
      + ", ".join(f"{n} sets with {v}" for v, n in summary["views_used"].items()))
for name in ["prepare", "reconstruct", "sinks", "end_to_end"]:
    latency = summary.get(name)
    if latency:
        print(f"- {name}: p50 {latency['p50_ms']:.0f} ms, p95 {latency['p95_ms']:.0f} ms")
if rss:
    settled = rss[len(rss) // 4:]
    print(f"- resident memory: {rss[0]:.0f} MiB at start, {max(rss):.0f} MiB peak, "
          f"{rss[-1]:.0f} MiB at the end; after the first quarter {min(settled):.0f}–{max(settled):.0f} MiB")
print("\n| camera | received | in sets | missing | duplicate | late | unmatched | trigger gaps |")
print("|---|---|---|---|---|---|---|---|")
for camera, counts in zip(summary["cameras"], summary["sync"]["cameras"]):
    print(f"| {camera['name']} | {counts['received']} | {counts['in_sets']} | {counts['missing']} | "
          f"{counts['duplicate']} | {counts['late']} | {counts['unmatched']} | {camera['trigger_gaps']} |")
print("\n| time (s) | frames | sets emitted | replaced | reconstructed | RSS (MiB) |")
print("|---|---|---|---|---|---|")
for s in samples:
    rss_text = f"{s['rss_mib']:.1f}" if s["rss_mib"] is not None else "-"
    print(f"| {s['seconds']:.0f} | {s['frames']} | {s['sets_emitted']} | {s['sets_replaced']} | "
          f"{s['sets_reconstructed']} | {rss_text} |")
