"""Reading nuScenes' per-sweep tables: ``rmp.data.readers.nuscenes.iter_records`` against ``json.loads``.

``sample_data.json`` and ``ego_pose.json`` of v1.0-trainval hold a record per lidar sweep, radar sweep
and camera image (millions of records, GBs): the reader streams them to keep only the keyframe lidar
poses. This writes ``--records`` synthetic ``sample_data`` records of the real layout (indent=0, as
the released tables) and prints the seconds and the peak resident memory of each way of reading them,
each in a fresh process.

    python benchmarks/nuscenes_tables.py --records 500000
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import resource
import tempfile
import time
from pathlib import Path


def write_table(path: Path, records: int) -> None:
    rows = ({"token": f"{k:032x}", "sample_token": f"{k // 30:032x}", "ego_pose_token": f"{k + 7:032x}",
             "calibrated_sensor_token": f"{k % 12:032x}", "timestamp": 1533151603547590 + 50_000 * k, "fileformat": "pcd",
             "is_key_frame": k % 30 == 0, "height": 0, "width": 0,
             "filename": f"sweeps/LIDAR_TOP/n008-2018-08-01-15-16-36-0400__LIDAR_TOP__{1533151603547590 + 50_000 * k}.pcd.bin",
             "prev": f"{k - 1:032x}", "next": f"{k + 1:032x}"} for k in range(records))
    with open(path, "w") as stream:
        stream.write("[\n")
        for k, row in enumerate(rows):
            stream.write(("," if k else "") + json.dumps(row, indent=0) + "\n")
        stream.write("]\n")


def read(way: str, path: str, queue) -> None:
    from rmp.data.readers.nuscenes import iter_records

    start = time.perf_counter()
    if way == "stream":
        keyframes = sum(1 for _, record in iter_records(Path(path)) if record["is_key_frame"])
    else:
        keyframes = sum(1 for record in json.loads(Path(path).read_bytes()) if record["is_key_frame"])
    queue.put((way, time.perf_counter() - start, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, keyframes))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--records", type=int, default=500_000)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "sample_data.json"
        write_table(path, args.records)
        size = path.stat().st_size / 2**20
        context = mp.get_context("spawn")
        for way in ("stream", "json.loads"):
            queue = context.Queue()
            process = context.Process(target=read, args=(way, str(path), queue))
            process.start()
            name, seconds, peak, keyframes = queue.get()
            process.join()
            print(f"{name:>10}: {args.records:,} records ({size:.0f} MiB) in {seconds:.1f} s "
                  f"({args.records / seconds / 1e3:.0f} k records/s), peak RSS {peak:.0f} MiB, {keyframes:,} keyframes")


if __name__ == "__main__":
    main()
