"""What a cache folder holds and how it is checked: file names, arrays, the manifest's schema, the
size and checksum of each shard file, and whether the occlusion labels of all shards agree.

Read by ``ScenarioCache`` (``rmp.data.cache.reader``) before it opens anything, by ``rmp data verify``
and by the writers (``rmp.data.cache.shards``), which record what is checked here.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from rmp.data.cache.encoding import CacheConfig
from rmp.scenario import FEATURES

if TYPE_CHECKING:
    from rmp.data.cache.reader import ScenarioCache


FORMAT_VERSION = 1
MANIFEST = "manifest.json"
PLAN = "plan.json"


# name -> (dtype, shape after the scenario axis, in terms of the cache config)
ARRAYS: dict[str, str] = {
    "states": "float32 [A, T, F]",
    "valid": "bool [A, T]",
    "agent_type": "int8 [A]",
    "track_ids": "str [A]",
    "scored": "bool [A]",
    "ego_index": "int16",
    "focal_index": "int16",
    "num_agents": "int16 (agents in the source scenario, before the cap)",
    "map_points": "float32 [M, P, 2]",
    "map_valid": "bool [M, P]",
    "map_type": "int8 [M]",
    "frame": "float64 [3] (origin x, origin y, theta of the scene frame in the source frame)",
    "scenario_id": "str",
}
# added by ``rmp label-occlusion``: visibility int8 [A, T] (rmp.scenario.Visibility) as seen from the
# agent ``occlusion_ego`` (int16), which need not be the recording ego (``ego_index``); with
# ``--observers V`` > 1 also ``VIEW_ARRAYS``: visibility_views int8 [V, A, T] as seen from
# occlusion_egos int16 [V] (view 0 equals visibility / occlusion_ego; -1: a view without observer)
VIEW_ARRAYS = ("visibility_views", "occlusion_egos")
LABEL_ARRAYS = ("visibility", "occlusion_ego") + VIEW_ARRAYS  # the only arrays a re-labelling writes or removes
# written at conversion where the source says who chose the ego and whom it constrains (``rmp data sumo
# --ego interacting``, ``encoding.ego_arrays``): ego_rule int8 (index into rmp.data.sumo.EGO_RULES),
# ego_episode int8 (index into rmp.data.sumo.EPISODE_KINDS, -1: none), follows_ego bool [A] (in-lane
# followers of the ego at the last history step, rows as in ``scored``; known in the simulation only)
EGO_ARRAYS = ("ego_rule", "ego_episode", "follows_ego")
OPTIONAL_ARRAYS = LABEL_ARRAYS + EGO_ARRAYS


class CacheError(RuntimeError):
    """A cache folder that cannot be used (wrong version, incomplete, config mismatch)."""


def file_record(path: Path) -> dict[str, Any]:
    """Size and SHA-256 of a file, as recorded in ``meta.json`` at write time."""
    import hashlib

    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return {"bytes": path.stat().st_size, "sha256": digest.hexdigest()}


def _read_json(path: Path) -> Any:
    """JSON of a cache file; a damaged one is a ``CacheError`` naming it."""
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise CacheError(f"{path}: damaged JSON ({error}); delete it and rerun the conversion") from None


def check_shard(folder: Path, checksums: bool = True) -> str | None:
    """What is wrong with a finished shard folder (``None`` if nothing): ``meta.json`` missing or
    damaged, a file missing, or its size / checksum not the one recorded at write time."""
    meta_path = folder / "meta.json"
    if not meta_path.exists():
        return f"{meta_path}: missing (a shard folder that was never finished)"
    try:
        meta = json.loads(meta_path.read_text())
        count, names, files = int(meta["count"]), list(meta["arrays"]), meta.get("files", {})
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as error:
        return f"{meta_path}: damaged ({type(error).__name__}: {error})"
    for name in names:
        path = folder / f"{name}.npy"
        if not path.exists():
            return f"{path}: missing"
        record = files.get(name)
        if record is None:  # written before checksums were recorded: the shape is all we can check
            try:
                length = np.load(path, mmap_mode="r", allow_pickle=False).shape[:1]
            except (OSError, ValueError, EOFError) as error:
                return f"{path}: unreadable ({type(error).__name__}: {error})"
            if count and length != (count,):
                return f"{path}: {length[0] if length else 0} rows, meta.json says {count}"
            continue
        size = path.stat().st_size
        if size != record["bytes"]:
            return f"{path}: {size} bytes, {record['bytes']} when written (truncated or overwritten)"
        if checksums and file_record(path)["sha256"] != record["sha256"]:
            return f"{path}: checksum differs from the one recorded when it was written (damaged)"
    return None


SHARD_NAME = re.compile(r"shard_\d{5}")
MANIFEST_KEYS = {  # key -> type; the optional ones are those older versions did not write
    "format_version": int, "source": str, "split": str, "time_step": (int, float), "history_steps": int,
    "future_steps": int, "cache_config": dict, "features": list, "count": int, "shards": list, "arrays": list,
}
OPTIONAL_MANIFEST_KEYS = {"extra": dict, "num_skipped": int, "skipped": list, "num_notes": int, "notes": list, "labels": dict}


def validate_manifest(manifest: Any, path: Path) -> None:
    """Check a manifest against its schema; a bad one is a ``CacheError`` naming the file and the key."""
    def bad(message: str) -> CacheError:
        return CacheError(f"{path}: {message}; not a manifest rmp wrote (convert the data again)")

    if not isinstance(manifest, dict):
        raise bad(f"holds a {type(manifest).__name__}, not an object")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise CacheError(f"{path.parent}: cache format version {version}, this rmp reads version {FORMAT_VERSION}; "
                         "convert the data again")
    missing = sorted(set(MANIFEST_KEYS) - set(manifest))
    extra = sorted(set(manifest) - set(MANIFEST_KEYS) - set(OPTIONAL_MANIFEST_KEYS))
    if missing or extra:
        raise bad(f"missing keys {missing}, unknown keys {extra}")
    for key, kind in {**MANIFEST_KEYS, **OPTIONAL_MANIFEST_KEYS}.items():
        if key in manifest and (not isinstance(manifest[key], kind) or isinstance(manifest[key], bool)):
            raise bad(f"'{key}' is a {type(manifest[key]).__name__}")
    fields = {field.name for field in dataclasses.fields(CacheConfig)}
    if set(manifest["cache_config"]) != fields:
        raise bad(f"'cache_config' has keys {sorted(manifest['cache_config'])}, expected {sorted(fields)}")
    if manifest["history_steps"] < 1 or manifest["future_steps"] < 0:
        raise bad("'history_steps' / 'future_steps' out of range")
    if manifest["features"] != list(FEATURES):
        raise bad(f"features {manifest['features']}, this rmp stores {list(FEATURES)}")
    unknown = sorted(set(manifest["arrays"]) - set(ARRAYS) - set(OPTIONAL_ARRAYS))
    if unknown or not set(ARRAYS) <= set(manifest["arrays"]):
        raise bad(f"'arrays' {manifest['arrays']}: unknown {unknown} or missing {sorted(set(ARRAYS) - set(manifest['arrays']))}")
    views = set(VIEW_ARRAYS) & set(manifest["arrays"])
    if views and not set(VIEW_ARRAYS) | {"visibility", "occlusion_ego"} <= set(manifest["arrays"]):
        raise bad(f"'arrays' lists {sorted(views)} without all of {sorted(set(VIEW_ARRAYS) | {'visibility', 'occlusion_ego'})} "
                  "(the views of a labelling come with its visibility and observers)")
    egos = set(EGO_ARRAYS) & set(manifest["arrays"])
    if egos and not {"ego_rule", "ego_episode"} <= egos:
        raise bad(f"'arrays' lists {sorted(egos)} without both of ego_rule, ego_episode (written together at conversion)")
    total = 0
    for i, shard in enumerate(manifest["shards"]):
        # "labels": the digest of the shard's occlusion labels (``label_digest``), once it has some
        if not isinstance(shard, dict) or set(shard) - {"labels"} != {"name", "count"} or not isinstance(shard.get("labels", ""), str):
            raise bad(f"shard entry {i} is {shard!r}, expected {{'name', 'count'}} (and a 'labels' digest)")
        # a name is a folder inside the cache: nothing like '../../etc' is ever opened
        if not isinstance(shard["name"], str) or not SHARD_NAME.fullmatch(shard["name"]):
            raise bad(f"shard entry {i} has the name {shard['name']!r}, expected shard_NNNNN")
        if not isinstance(shard["count"], int) or isinstance(shard["count"], bool) or shard["count"] < 0:
            raise bad(f"shard entry {i} has the count {shard['count']!r}")
        total += shard["count"]
    if total != manifest["count"]:
        raise bad(f"'count' {manifest['count']}, the shards hold {total}")


INTERRUPTED_LABELLING = "an interrupted re-labelling"  # in every ``label_problems`` text


def label_digest(record: dict[str, Any]) -> str:
    """``METHOD-HASH``: the labels' method and a digest of every parameter that made them (the
    ``record`` of ``replace_shard_arrays``, e.g. ``rmp.occlusion.label_cache``'s); equal digests, equal labels."""
    import hashlib

    text = json.dumps(record, sort_keys=True, default=str)
    return f"{record.get('method', 'labels')}-{hashlib.sha256(text.encode()).hexdigest()[:12]}"


def label_problems(cache: ScenarioCache) -> list[str]:
    """The occlusion labels of a cache, if they disagree: shards labelled by different runs (a
    re-labelling killed part-way), labelled shards beside unlabelled ones, or a shard whose labels
    are not those the manifest records. One problem, naming the shards and the command that makes
    the labels whole again; ``[]`` when they agree (or the cache was never labelled)."""
    manifest = cache.manifest
    entries = [entry for entry in manifest["shards"] if entry["count"] > 0]
    if "labels" not in manifest and not any("labels" in entry for entry in entries):
        return []
    records: dict[str, dict[str, Any] | None] = {}
    disowned = []  # shards whose labels are not the ones the manifest records for them
    for entry in entries:
        try:
            record = _read_json(cache.path / entry["name"] / "meta.json").get("labels")
        except (OSError, CacheError, AttributeError):
            continue  # a missing or damaged shard: check_shard and _shard report it
        records[entry["name"]] = record = record if isinstance(record, dict) else None
        if "labels" in entry and entry["labels"] != (label_digest(record) if record else None):
            disowned.append(entry["name"])
    expected = manifest.get("labels")
    groups: dict[str, list[str]] = {}
    for name, record in records.items():
        groups.setdefault(label_digest(record) if record else "no labels", []).append(name)
    if not disowned and list(groups) == [label_digest(expected) if expected else "no labels"]:
        return []
    from rmp.occlusion import label_command

    def listed(names: list[str]) -> str:
        return ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")

    found = "; ".join(f"{digest}: {listed(names)}" for digest, names in groups.items())
    newest = next((record for record in records.values() if record), None) or expected  # every run starts at the first shard
    advice = f"finish it: `{label_command(cache.path, newest)}`"
    if expected and newest != expected:
        advice += f" (or go back to the manifest's labels: `{label_command(cache.path, expected)}`)"
    says = label_digest(expected) if expected else "no labels"
    mismatch = f"; the manifest records other labels for {listed(disowned)}" if disowned else ""
    return [f"{cache.path}: occlusion labels of different runs in one cache ({found}; the manifest says {says}{mismatch}): "
            f"{INTERRUPTED_LABELLING}; {advice}"]
