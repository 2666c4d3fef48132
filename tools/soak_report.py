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


def slope_per_minute(key):
    """Least-squares growth of `key` over the second half of the run, MiB/min."""
    points = [(s["seconds"] / 60, s[key]) for s in samples[len(samples) // 2:] if s.get(key) is not None]
    if len(points) < 2:
        return None
    mx = sum(x for x, _ in points) / len(points)
    my = sum(y for _, y in points) / len(points)
    sxx = sum((x - mx) ** 2 for x, _ in points)
    return sum((x - mx) * (y - my) for x, y in points) / sxx if sxx else None


if rss:
    settled = rss[len(rss) // 4:]
    print(f"- resident memory: {rss[0]:.0f} MiB at start, {max(rss):.0f} MiB peak, "
          f"{rss[-1]:.0f} MiB at the end; after the first quarter {min(settled):.0f}–{max(settled):.0f} MiB")
for key, name in [("rss_mib", "resident memory"), ("heap_mib", "heap in use")]:
    slope = slope_per_minute(key)
    if slope is not None:
        print(f"- {name}: growth over the second half {slope:+.3f} MiB/min (least squares)")
print("\n| camera | received | in sets | missing | duplicate | late | unmatched | trigger gaps |")
print("|---|---|---|---|---|---|---|---|")
for camera, counts in zip(summary["cameras"], summary["sync"]["cameras"]):
    print(f"| {camera['name']} | {counts['received']} | {counts['in_sets']} | {counts['missing']} | "
          f"{counts['duplicate']} | {counts['late']} | {counts['unmatched']} | {camera['trigger_gaps']} |")
print("\n| time (s) | frames | sets emitted | replaced | reconstructed | RSS (MiB) | heap in use (MiB) |")
print("|---|---|---|---|---|---|---|")
for s in samples:
    rss_text = f"{s['rss_mib']:.1f}" if s["rss_mib"] is not None else "-"
    heap_text = f"{s['heap_mib']:.1f}" if s.get("heap_mib") is not None else "-"
    print(f"| {s['seconds']:.0f} | {s['frames']} | {s['sets_emitted']} | {s['sets_replaced']} | "
          f"{s['sets_reconstructed']} | {rss_text} | {heap_text} |")
