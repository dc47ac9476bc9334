"""Speed of the flight simulator (not a test): a default flight, timed.

    .venv/bin/python benchmarks/simulate.py [--repeat 3] [--images 24] [--width 1500]

Prints the median wall time of ground generation, of rendering one photo (render + JPEG +
EXIF + mask + footprint) and of the whole flight, the CPU time (a fairer number on a shared
machine: printed with the load average), plus the peak resident memory.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import tempfile
import time
from pathlib import Path


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--images", type=int, default=24)
    ap.add_argument("--width", type=int, default=1500)
    args = ap.parse_args()

    from damagemap.simulate import FlightSpec, simulate_flight

    totals, grounds, per_photo, cpus = [], [], [], []
    for i in range(args.repeat):
        with tempfile.TemporaryDirectory(prefix="simbench_") as tmp:
            spec = FlightSpec(images=args.images, width=args.width, seed=i)
            t0, c0 = time.perf_counter(), time.process_time()
            sim = simulate_flight(Path(tmp) / "sim", spec)
            total = time.perf_counter() - t0
            cpus.append(time.process_time() - c0)
        totals.append(total)
        grounds.append(sim.stats["seconds_ground"])
        per_photo.append((total - sim.stats["seconds_ground"]) / args.images)
        print(
            f"run {i}: total {total:.1f} s, ground {sim.stats['seconds_ground']:.1f} s "
            f"({sim.stats['texture_size_px'][0]} x {sim.stats['texture_size_px'][1]} texels at "
            f"{sim.stats['texture_resolution_m']:.2f} m), {per_photo[-1]:.2f} s/photo, "
            f"CPU {cpus[-1]:.1f} s, load average {os.getloadavg()[0]:.1f}"
        )
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"median total      {statistics.median(totals):.1f} s for {args.images} photos of {args.width} px"
    )
    print(f"median CPU time   {statistics.median(cpus):.1f} s (all threads)")
    print(f"median ground     {statistics.median(grounds):.1f} s")
    print(f"median per photo  {statistics.median(per_photo):.2f} s")
    print(f"peak memory       {peak_mb:.0f} MB")


if __name__ == "__main__":
    main()
