"""Reading a cache: ``ScenarioCache``, a read-only, memory-mapped view of one cache folder."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from rmp.data.cache.encoding import CacheConfig
from rmp.data.cache.manifest import MANIFEST, PLAN, VIEW_ARRAYS, CacheError, _read_json, label_problems, validate_manifest
from rmp.data.cache.shards import recover_swaps
from rmp.scenario import Scenario, SceneFrame


SPLIT_NAMES = ("train", "val", "test")


def no_cache_error(folder: str | os.PathLike) -> CacheError:
    """The error for a folder that holds no finished cache, naming the command that makes one: an
    unfinished conversion is rerun; a data root (caches in its sub-folders) needs one split named;
    otherwise ``rmp data sumo ROOT`` (for a train / val / test folder) or ``rmp data convert``."""
    folder = Path(folder)
    if (folder / PLAN).exists():
        return CacheError(f"{folder}: no {MANIFEST}; not a finished scenario cache (conversion unfinished: rerun it)")
    splits = sorted(path.parent.name for path in folder.glob(f"*/{MANIFEST}")) if folder.is_dir() else []
    if splits:
        example = "test" if "test" in splits else splits[0]
        return CacheError(f"{folder}: a data root holding the caches {', '.join(splits)}, not one cache; name one split "
                          f"(--data {folder} --split {example}, or the folder {folder / example})")
    if (folder.parent / MANIFEST).exists():  # `--data ROOT/val`: the split folder given as the data root
        return CacheError(f"{folder}: no cache; {folder.parent} is one cache (a split), not a data root holding them: "
                          f"--data {folder.parent.parent} --split {folder.parent.name}")
    convert = f"`rmp data convert SOURCE IN {folder}`"
    if folder.name in SPLIT_NAMES:
        return CacheError(f"{folder}: no cache; make one with `rmp data sumo {folder.parent}` (or {convert} from a dataset on disk)")
    return CacheError(f"{folder}: no cache; make one with {convert} (or `rmp data sumo ROOT` for ROOT/train, ROOT/val, ROOT/test)")


class ScenarioCache:
    """Read-only, memory-mapped view of one cache folder. ``cache[i]`` -> dict of arrays."""

    def __init__(self, folder: str | os.PathLike, check_labels: bool = True):
        """``check_labels``: refuse (``CacheError``) a cache whose shards' occlusion labels disagree
        (``label_problems``); off only for what repairs or reports that (label-occlusion, verify)."""
        self.path = Path(folder)
        manifest_path = self.path / MANIFEST
        if not manifest_path.exists():
            raise no_cache_error(self.path)
        try:
            self.manifest = json.loads(manifest_path.read_text())
        except (json.JSONDecodeError, UnicodeDecodeError) as error:
            raise CacheError(f"{manifest_path}: unreadable manifest: {error}") from error
        validate_manifest(self.manifest, manifest_path)
        self.history_steps: int = self.manifest["history_steps"]
        self.future_steps: int = self.manifest["future_steps"]
        self.time_step: float = self.manifest["time_step"]
        self.config = CacheConfig(**self.manifest["cache_config"])
        counts = [s["count"] for s in self.manifest["shards"]]
        self._shard_names = [s["name"] for s in self.manifest["shards"] if s["count"] > 0]
        self._shard_counts = [c for c in counts if c > 0]
        self._offsets = np.cumsum([0] + self._shard_counts)
        self.arrays: list[str] = list(self.manifest["arrays"])
        self._maps: dict[int, dict[str, np.ndarray]] = {}
        recover_swaps(self.path)
        problems = label_problems(self) if check_labels else []
        if problems:
            raise CacheError(problems[0])
        if check_labels and VIEW_ARRAYS[0] in self.arrays:  # stale views are refused here, not at the first batch
            self._record_observers(self.manifest.get("labels"), manifest_path)

    def __len__(self) -> int:
        return int(self._offsets[-1])

    @property
    def num_steps(self) -> int:
        return self.history_steps + self.future_steps

    def has(self, name: str) -> bool:
        return name in self.arrays

    @property
    def observers(self) -> int:
        """Views V of the occlusion labels: the count of ``visibility_views`` (``rmp label-occlusion
        --observers V``), 1 for ``visibility`` alone, 0 without labels."""
        if "visibility" not in self.arrays:
            return 0
        if VIEW_ARRAYS[0] not in self.arrays:
            return 1
        return self._record_observers(self.manifest.get("labels"), self.path / MANIFEST)

    def _record_observers(self, record: Any, where: Path) -> int:
        """V of a labelling record that goes with ``visibility_views`` (the manifest's or a shard's)."""
        observers = record.get("observers") if isinstance(record, dict) else None
        if isinstance(observers, int) and not isinstance(observers, bool) and observers >= 2:
            return observers
        from rmp.occlusion import label_command

        again = f"`{label_command(self.path, record)}`" if isinstance(record, dict) else "`rmp label-occlusion` again"
        recorded = "no number of observers" if observers is None else f"the number of observers {observers!r}"
        raise CacheError(f"{where}: the cache holds {', '.join(VIEW_ARRAYS)}, but its labels record {recorded}: "
                         f"views left from an earlier labelling beside labels of one observer; label the cache again: {again}")

    def _shard_observers(self, shard: int) -> int | None:
        """V of one shard's views, from the labels in its ``meta.json`` (written with its arrays); ``None``
        when the cache has no views."""
        if VIEW_ARRAYS[0] not in self.arrays:
            return None
        meta_path = self.path / self._shard_names[shard] / "meta.json"
        try:
            meta = _read_json(meta_path)
        except OSError as error:
            raise CacheError(f"{meta_path}: cannot be read ({type(error).__name__}: {error}); "
                             f"run `rmp data verify {self.path}`") from None
        return self._record_observers(meta.get("labels") if isinstance(meta, dict) else None, meta_path)

    def _shard(self, shard: int) -> dict[str, np.ndarray]:
        arrays = self._maps.get(shard)
        if arrays is None:  # opened lazily, so each loader worker maps its own files
            folder = self.path / self._shard_names[shard]
            arrays = {}
            shapes = self.expected_shapes(self._shard_counts[shard], self._shard_observers(shard))
            for name in self.arrays:
                path = folder / f"{name}.npy"
                try:
                    arrays[name] = np.load(path, mmap_mode="r", allow_pickle=False)
                except (OSError, ValueError, EOFError) as error:
                    raise CacheError(f"{path}: cannot be read ({type(error).__name__}: {error or 'empty file'}); "
                                     f"run `rmp data verify {self.path}` and convert the data again") from None
                shape = arrays[name].shape
                wanted = shapes[name]
                if shape != wanted:
                    raise CacheError(f"{path}: shape {shape}, the manifest implies {wanted}; the shard is damaged, "
                                     "convert the data again")
            self._maps[shard] = arrays
        return arrays

    def expected_shapes(self, count: int, observers: int | None = None) -> dict[str, tuple[int, ...]]:
        """Shape of each array of a shard of ``count`` rows, from the manifest's cache config; the
        views' (``visibility_views``, ``occlusion_egos``) too when ``observers`` V is given."""
        a, t, f = self.config.max_agents, self.num_steps, len(self.manifest["features"])
        m, p = self.config.max_polylines, self.config.points_per_polyline
        shapes = {"states": (count, a, t, f), "valid": (count, a, t), "agent_type": (count, a), "track_ids": (count, a),
                  "scored": (count, a), "ego_index": (count,), "focal_index": (count,), "num_agents": (count,),
                  "map_points": (count, m, p, 2), "map_valid": (count, m, p), "map_type": (count, m), "frame": (count, 3),
                  "scenario_id": (count,), "visibility": (count, a, t), "occlusion_ego": (count,),
                  "ego_rule": (count,), "ego_episode": (count,), "follows_ego": (count, a)}
        if observers is not None:
            shapes.update(visibility_views=(count, observers, a, t), occlusion_egos=(count, observers))
        return shapes

    def locate(self, index: int) -> tuple[int, int]:
        if not -len(self) <= index < len(self):
            raise IndexError(f"scenario index {index} out of range for {len(self)} scenarios in {self.path}")
        index %= len(self)
        shard = int(np.searchsorted(self._offsets, index, side="right") - 1)
        return shard, index - int(self._offsets[shard])

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        shard, local = self.locate(index)
        return {name: array[local] for name, array in self._shard(shard).items()}

    def shard_arrays(self) -> Iterator[dict[str, np.ndarray]]:
        """Each shard's memory-mapped arrays in turn (for whole-cache passes such as statistics)."""
        for shard in range(len(self._shard_names)):
            yield self._shard(shard)

    def shard_folders(self) -> list[Path]:
        return [self.path / name for name in self._shard_names]

    def scenario(self, index: int) -> Scenario:
        """Decode row ``index`` into a ``Scenario`` in the scene frame (padding dropped)."""
        row = self[index]
        keep = np.asarray(row["valid"]).any(axis=1)
        k = int(np.flatnonzero(keep).max()) + 1 if keep.any() else 0
        lines = np.asarray(row["map_valid"]).any(axis=1)
        m = int(np.flatnonzero(lines).max()) + 1 if lines.any() else 0
        return Scenario(
            scenario_id=str(row["scenario_id"]),
            source=self.manifest["source"],
            states=np.array(row["states"][:k]),
            valid=np.array(row["valid"][:k]),
            agent_type=np.array(row["agent_type"][:k]),
            track_ids=np.array(row["track_ids"][:k]),
            ego_index=int(row["ego_index"]),
            focal_index=int(row["focal_index"]),
            scored=np.array(row["scored"][:k]),
            history_steps=self.history_steps,
            future_steps=self.future_steps,
            time_step=self.time_step,
            map_points=np.array(row["map_points"][:m]),
            map_valid=np.array(row["map_valid"][:m]),
            map_type=np.array(row["map_type"][:m]),
            visibility=np.array(row["visibility"][:k]) if "visibility" in row else None,
            frame=SceneFrame.from_array(np.asarray(row["frame"])),
        )

    def __getstate__(self) -> dict[str, Any]:  # memory maps are reopened in each worker process
        state = self.__dict__.copy()
        state["_maps"] = {}
        return state
