#!/usr/bin/env python3
"""Where the heap grew between two moments of a heaptrack recording.

heaptrack_print reports peaks and leaks at exit; a long-running process that
frees everything on shutdown shows neither. This reads the raw heaptrack
data (zstd, `heaptrack -o FILE PROGRAM`) and prints the heap in use per
minute (lowest and highest), then the live bytes gained between --from-s
and --to-s, grouped by the first frame that matches one of --groups, and
the top call stacks.

Usage: python3 tools/heaptrack_growth.py FILE.zst --from-s 120 --to-s 700
"""

import argparse
import collections
import subprocess

DEFAULT_GROUPS = "RrdManifestBuilder,re_log_encoding,re_chunk,re_sdk,candle,iceoryx2,tofu_rig"
NOISE = ("alloc::", "core::", "RawVec", "hashbrown", "_rdl_", "__rust", "std3sys5alloc", "GlobalAlloc")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("file")
    parser.add_argument("--from-s", type=float, required=True)
    parser.add_argument("--to-s", type=float, required=True)
    parser.add_argument("--groups", default=DEFAULT_GROUPS, help="comma-separated frame substrings")
    parser.add_argument("--stacks", type=int, default=5, help="top call stacks to print")
    args = parser.parse_args()

    strings, ips, traces = [None], [None], [None]
    sizes, info_trace = [], []
    live = collections.Counter()
    snapshots = {}
    moments = [args.from_s * 1000, args.to_s * 1000]
    heap, low, high, minute, rss_pages = 0, float("inf"), 0, 0, 0
    stream = subprocess.Popen(["zstdcat", args.file], stdout=subprocess.PIPE).stdout
    for line in stream:
        kind = line[0]
        if kind == 43:  # '+': allocation of an allocation-info index
            i = int(line[2:], 16)
            live[i] += 1
            heap += sizes[i]
            high = max(high, heap)
        elif kind == 45:  # '-': free
            i = int(line[2:], 16)
            live[i] -= 1
            heap -= sizes[i]
            low = min(low, heap)
        elif kind == 97:  # 'a': allocation info (size, trace)
            _, size, trace = line.split()[:3]
            sizes.append(int(size, 16))
            info_trace.append(int(trace, 16))
        elif kind == 99:  # 'c': time, ms
            t = int(line[2:], 16)
            for k, moment in enumerate(moments):
                if k not in snapshots and t >= moment:
                    snapshots[k] = collections.Counter(live)
            if t // 60000 != minute:
                print(f"minute {minute:4d}: heap {low / 2**20:8.2f}–{high / 2**20:8.2f} MiB, "
                      f"RSS {rss_pages * 4096 / 2**20:8.1f} MiB")
                minute, low, high = t // 60000, float("inf"), 0
        elif kind == 82:  # 'R': RSS, pages
            rss_pages = int(line[2:], 16)
        elif kind == 115:  # 's': string
            parts = line.decode(errors="replace").rstrip("\n").split(" ", 2)
            strings.append(parts[2] if len(parts) > 2 else "")
        elif kind == 105:  # 'i': instruction pointer, module, [function, file, line]…
            ips.append([int(x, 16) for x in line.split()[2:]])
        elif kind == 116:  # 't': trace (ip, parent)
            _, ip, parent = line.split()[:3]
            traces.append((int(ip, 16), int(parent, 16)))
    if len(snapshots) < 2:
        raise SystemExit(f"{args.file}: the recording ends before {args.to_s} s")

    def frames(trace):
        out = []
        while trace:
            ip, parent = traces[trace]
            entry = ips[ip]
            out.append((strings[entry[1]] or "?") if len(entry) > 1 else "?")
            trace = parent
        return out

    gained = collections.Counter()
    for i in set(snapshots[0]) | set(snapshots[1]):
        gained[info_trace[i]] += (snapshots[1][i] - snapshots[0][i]) * sizes[i]
    print(f"\nlive heap gained from {args.from_s:.0f} s to {args.to_s:.0f} s: "
          f"{sum(gained.values()) / 2**20:.3f} MiB")
    groups = args.groups.split(",")
    by_group = collections.Counter()
    for trace, size in gained.items():
        names = frames(trace)
        group = next((g for g in groups if any(g in n for n in names)), "other")
        by_group[group] += size
    for group, size in by_group.most_common():
        print(f"  {size / 2**20:8.3f} MiB  {group}")
    for trace, size in gained.most_common(args.stacks):
        print(f"\n{size / 2**20:.3f} MiB from:")
        for name in [n for n in frames(trace) if not any(x in n for x in NOISE)][:12]:
            print(f"    {name[:140]}")


if __name__ == "__main__":
    main()
