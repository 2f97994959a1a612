"""Writing a cache: work units converted on several processes into shards, each written into a
temporary folder and renamed into place, under the folder's lock; a rerun converts only the missing
(or damaged) shards; the manifest is written last (``finalize``). ``replace_shard_arrays`` adds
arrays (occlusion labels) to every shard of a finished cache in the same atomic way.
"""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
import shutil
import traceback
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import TYPE_CHECKING, Any, Callable, Iterable, Sequence

import numpy as np

from rmp.data.cache.encoding import CacheConfig, encode
from rmp.data.cache.manifest import (
    ARRAYS,
    FORMAT_VERSION,
    LABEL_ARRAYS,
    MANIFEST,
    OPTIONAL_ARRAYS,
    PLAN,
    CacheError,
    _read_json,
    check_shard,
    file_record,
    label_digest,
)
from rmp.scenario import FEATURES, Scenario, ScenarioError

if TYPE_CHECKING:
    from rmp.data.cache.reader import ScenarioCache


log = logging.getLogger(__name__)

MAX_NOTES = 100  # notes kept per shard and in the manifest (all are counted)


@dataclasses.dataclass
class Skip:
    """A work item that produced no scenario, and why."""

    item: str
    reason: str


def _write_error(path: Path, error: OSError) -> CacheError:
    """A failed write in words, naming the file: numpy reports a full disk as "197120 requested and
    30688 written", which says neither what was written nor why it stopped."""
    short = error.errno is None and "requested and" in str(error) and "written" in str(error)
    if error.errno in (errno.ENOSPC, errno.EDQUOT) or short:
        why = "no space left on device" if error.errno != errno.EDQUOT else "disk quota exceeded"
        detail = f"short write: {error}" if short else (error.strerror or str(error))
        return CacheError(f"{why} while writing {path}: {detail}; nothing of it was kept: free space and rerun "
                          "(finished shards are kept)")
    return CacheError(f"{path}: cannot be written: {error}")


def _write_json_atomic(path: Path, payload: Any) -> None:
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "w") as handle:
            json.dump(payload, handle, indent=2, sort_keys=True, default=str)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as error:
        tmp.unlink(missing_ok=True)
        raise _write_error(path, error) from error


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def shard_name(index: int) -> str:
    return f"shard_{index:05d}"


def write_shard(
    folder: Path, index: int, rows: list[dict[str, np.ndarray]], skipped: list[Skip], notes: Sequence[str] = ()
) -> int:
    """Write one shard atomically: a temporary folder, fsynced, then renamed into place. A failed write
    (a full disk) removes the temporary folder and raises ``CacheError`` naming the file."""
    final = folder / shard_name(index)
    tmp = folder / f".{shard_name(index)}.tmp-{os.getpid()}"
    names = list(ARRAYS) + [name for name in OPTIONAL_ARRAYS if rows and name in rows[0]]
    for row in rows:  # a shard's rows hold the same optional arrays (a reader records them for all or none)
        if set(row) & set(OPTIONAL_ARRAYS) != set(names) - set(ARRAYS):
            raise CacheError(f"{final}: scenario {str(row.get('scenario_id', '?'))!r} has the optional arrays "
                             f"{sorted(set(row) & set(OPTIONAL_ARRAYS))}, the shard's first row "
                             f"{sorted(set(names) - set(ARRAYS))}; rows of one shard must hold the same ones")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    try:
        for name in names:
            if rows:
                array = np.stack([row[name] for row in rows])
            else:
                array = np.zeros((0,), np.float32)
            try:
                with open(tmp / f"{name}.npy", "wb") as handle:
                    np.save(handle, array, allow_pickle=False)
                    handle.flush()
                    os.fsync(handle.fileno())
            except OSError as error:
                raise _write_error(final / f"{name}.npy", error) from error
        # names and reasons may quote a file name that is not UTF-8: stored escaped, so they print
        meta = {"count": len(rows), "skipped": [{"item": safe_name(s.item), "reason": safe_name(s.reason)} for s in skipped],
                "arrays": names, "num_notes": len(notes), "notes": [safe_name(n) for n in notes[:MAX_NOTES]],
                "files": {n: file_record(tmp / f"{n}.npy") for n in names}}
        _write_json_atomic(tmp / "meta.json", meta)
        _fsync_dir(tmp)
        os.rename(tmp, final)
    except BaseException:  # no partial shard: the next run converts this one again
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    _fsync_dir(folder)
    return len(rows)


ConvertFn = Callable[[Any], Iterable["Scenario | Skip"]]


def _describe(item: Any) -> str:
    return str(item)


def _run_shard(
    folder: str, index: int, items: Sequence[Any], convert: ConvertFn, config: CacheConfig, num_steps: int
) -> tuple[int, int, list[dict[str, str]]]:
    rows: list[dict[str, np.ndarray]] = []
    skipped: list[Skip] = []
    notes: list[str] = []
    for item in items:
        try:
            for result in convert(item):
                if isinstance(result, Skip):
                    skipped.append(result)
                    continue
                try:
                    rows.append(encode(result, config, num_steps))
                    notes += [f"{result.scenario_id}: {note}" for note in result.metadata.get("notes", ())]
                except (ScenarioError, ValueError) as error:
                    skipped.append(Skip(f"{_describe(item)}#{result.scenario_id}", str(error)))
        except Exception as error:  # one bad item never stops the batch; it is listed instead
            reason = f"{type(error).__name__}: {error}"
            if not isinstance(error, (ValueError, OSError, KeyError, ScenarioError)):
                reason += "\n" + traceback.format_exc(limit=3)
            skipped.append(Skip(_describe(item), reason))
    count = write_shard(Path(folder), index, rows, skipped, notes)
    return index, count, [dataclasses.asdict(s) for s in skipped]


@dataclasses.dataclass
class CacheSummary:
    """What a conversion made. ``notes``: the first corrections readers reported (swapped sizes,
    replaced velocities...), ``num_notes`` all of them; ``horizons``: how the grid was chosen."""

    path: Path
    count: int
    skipped: list[dict[str, str]]
    shards: int
    resumed_shards: int
    retried_shards: int = 0
    repaired_shards: int = 0  # finished shards found damaged on resume and converted again
    notes: list[str] = dataclasses.field(default_factory=list)
    num_notes: int = 0
    horizons: str = ""
    warnings: list[str] = dataclasses.field(default_factory=list)  # the reader's (``DatasetPlan.warnings``)


def write_cache(
    folder: str | os.PathLike,
    items: Sequence[Any],
    convert: ConvertFn,
    *,
    source: str,
    split: str,
    time_step: float,
    history_steps: int,
    future_steps: int,
    config: CacheConfig | None = None,
    items_per_shard: int = 256,
    workers: int = 1,
    extra: dict[str, Any] | None = None,
    progress: bool = True,
    strict: bool = False,
    retry_skipped: bool = False,
) -> CacheSummary:
    """Convert ``items`` with ``convert`` (a picklable function: item -> scenarios / skips) into a cache.

    Resumes a folder made by an earlier, interrupted call with the same plan; refuses a folder
    made with a different one. ``strict`` raises after the run if anything was skipped.
    ``retry_skipped`` converts again every finished shard that skipped items (e.g. after the
    broken input files were fixed); other finished shards are kept.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if config is not None and (config.max_agents < 1 or config.max_polylines < 1):
        raise ValueError(f"max_agents and max_polylines must be >= 1, got {config.max_agents}, {config.max_polylines}")
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    with _folder_lock(out):
        shutil.rmtree(work_folder(out), ignore_errors=True)  # what a killed run left
        try:
            return _write_cache(out, items, convert, source=source, split=split, time_step=time_step,
                                history_steps=history_steps, future_steps=future_steps, config=config,
                                items_per_shard=items_per_shard, workers=workers, extra=extra, progress=progress,
                                strict=strict, retry_skipped=retry_skipped)
        finally:
            shutil.rmtree(work_folder(out), ignore_errors=True)


LOCK = ".lock"
WORK = ".work"


def work_folder(folder: str | os.PathLike) -> Path:
    """Scratch space for the convert functions of a conversion into ``folder`` (SUMO's simulation
    files): emptied when a conversion starts, under the folder lock (so never under a running one),
    and removed when it ends. A SIGKILL runs no cleanup; its leftovers go with the next run."""
    return Path(folder) / WORK


class _folder_lock:
    """An exclusive lock on a cache folder for one conversion: ``.lock`` holds the owner's pid. The
    kernel releases it when the owner dies, however it dies, so a stale lock is simply taken over;
    a lock held by a live conversion is a ``CacheError`` naming its pid."""

    def __init__(self, folder: Path, wait: float = 5.0, what: str = "conversion"):
        self.path = folder / LOCK
        self.wait = wait  # seconds: the workers of a killed owner take about one to end themselves
        self.what = what  # what holds it: a conversion, or a re-labelling (``replace_shard_arrays``)

    def __enter__(self):
        import fcntl
        import time

        self.handle = open(self.path, "a+")
        deadline = time.monotonic() + self.wait
        while True:
            try:
                fcntl.flock(self.handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except OSError:
                self.handle.seek(0)
                holder = self.handle.read().strip()  # "pid N", or "pid N WHAT" for another activity than a conversion
                parts = holder.split()
                owner = int(parts[1]) if len(parts) >= 2 and parts[0] == "pid" and parts[1].isdigit() else None
                activity, holder = " ".join(parts[2:]) or "conversion", " ".join(parts[:2])
                if owner is not None and not _alive(owner) and time.monotonic() < deadline:
                    time.sleep(0.2)  # the owner is dead: its orphaned workers are ending
                    continue
                self.handle.close()
                if owner is not None and not _alive(owner):
                    raise CacheError(f"{self.path.parent}: the {activity} that held this folder ({holder}) has ended, "
                                     "but processes it started still hold its lock; end them, then rerun") from None
                raise CacheError(f"{self.path.parent}: another {activity} ({holder or 'another process'}) is writing into "
                                 "this folder; wait for it or choose another folder") from None
        self.handle.seek(0)
        self.handle.truncate()
        self.handle.write(f"pid {os.getpid()}" + ("" if self.what == "conversion" else f" {self.what}"))
        self.handle.flush()
        return self

    def __exit__(self, *exc) -> None:
        self.handle.close()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def _write_cache(out: Path, items, convert, *, source, split, time_step, history_steps, future_steps, config,
                 items_per_shard, workers, extra, progress, strict, retry_skipped) -> CacheSummary:
    config = config or CacheConfig()
    groups = [list(items[i : i + items_per_shard]) for i in range(0, len(items), items_per_shard)]
    plan = {
        "format_version": FORMAT_VERSION,
        "source": source,
        "split": split,
        "time_step": time_step,
        "history_steps": history_steps,
        "future_steps": future_steps,
        "cache_config": dataclasses.asdict(config),
        "num_items": len(items),
        "items_per_shard": items_per_shard,
        "num_shards": len(groups),
        "items_digest": _digest([_describe(item) for item in items]),
        "extra": extra or {},
    }
    plan = json.loads(json.dumps(plan, default=str))
    plan_path = out / PLAN
    if plan_path.exists():
        previous = _read_json(plan_path)
        if previous != plan:
            changed = sorted(k for k in set(plan) | set(previous) if plan.get(k) != previous.get(k))
            raise CacheError(f"{out}: this folder holds a cache made with a different plan (differs in {changed}); use a new folder")
    else:
        if any(out.glob("shard_*")):
            raise CacheError(f"{out}: holds shards but no {PLAN}; not a cache this version wrote")
        _write_json_atomic(plan_path, plan)
    for stale in out.glob(".shard_*.tmp-*"):  # left by a killed writer
        shutil.rmtree(stale, ignore_errors=True)
    retried = 0
    if retry_skipped:
        for i in range(len(groups)):
            meta_path = out / shard_name(i) / "meta.json"
            if meta_path.exists() and json.loads(meta_path.read_text()).get("skipped"):
                shutil.rmtree(out / shard_name(i))
                retried += 1
    repaired = 0
    for i in range(len(groups)):  # a finished shard is trusted only if its files are those written
        shard = out / shard_name(i)
        if shard.exists():
            problem = check_shard(shard)
            if problem:
                log.warning("rebuilding %s: %s", shard, problem)
                shutil.rmtree(shard)
                repaired += 1
    todo = [i for i in range(len(groups)) if not (out / shard_name(i) / "meta.json").exists()]
    resumed = len(groups) - len(todo)
    num_steps = history_steps + future_steps
    bar = _progress(total=len(groups), initial=resumed, desc=f"{source}/{split}", enabled=progress)
    try:
        if workers <= 1 or len(todo) <= 1:
            for i in todo:
                _run_shard(str(out), i, groups[i], convert, config, num_steps)
                bar.update(1)
        else:
            pool = ProcessPoolExecutor(max_workers=workers, initializer=_watch_parent, initargs=(os.getpid(),))
            try:
                futures = [pool.submit(_run_shard, str(out), i, groups[i], convert, config, num_steps) for i in todo]
                for future in as_completed(futures):
                    future.result()
                    bar.update(1)
            except BaseException:  # Ctrl-C, SIGTERM or a failed shard: drop the queued work, stop the workers now
                _stop_pool(pool)
                raise
            pool.shutdown()
    finally:
        bar.close()
    summary = finalize(out)
    if strict and summary.skipped:
        raise CacheError(f"{out}: {len(summary.skipped)} items skipped (strict): first: {summary.skipped[0]}")
    return dataclasses.replace(summary, resumed_shards=resumed, retried_shards=retried, repaired_shards=repaired)


def _watch_parent(parent: int) -> None:
    """Pool initializer: a worker ends itself once the conversion that started it is gone. After a
    SIGKILL of the conversion its workers would otherwise wait forever, holding the folder lock."""
    import threading
    import time

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, name="rmp-watch-parent", daemon=True).start()


def _stop_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel what has not started and end the running workers (their shards are redone on resume:
    a shard being written is only a temporary folder until it is renamed)."""
    pool.shutdown(wait=False, cancel_futures=True)
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        if process.is_alive():
            process.terminate()
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        process.join(timeout=5)


def finalize(folder: Path) -> CacheSummary:
    """Write the manifest from the plan and the completed shards."""
    plan = _read_json(folder / PLAN)
    shards, skipped, notes, count, num_notes = [], [], [], 0, 0
    arrays: set[str] | None = None
    for i in range(plan["num_shards"]):
        meta_path = folder / shard_name(i) / "meta.json"
        if not meta_path.exists():
            raise CacheError(f"{folder}: {shard_name(i)} is missing; rerun the conversion to finish it")
        meta = _read_json(meta_path)
        shards.append({"name": shard_name(i), "count": meta["count"]})
        skipped.extend(meta["skipped"])
        notes.extend(meta.get("notes", [])[: max(MAX_NOTES - len(notes), 0)])
        num_notes += int(meta.get("num_notes", 0))
        count += meta["count"]
        if meta["count"]:
            names = set(meta["arrays"])
            arrays = names if arrays is None else arrays & names
    manifest = {
        key: plan[key]
        for key in ("format_version", "source", "split", "time_step", "history_steps", "future_steps", "cache_config", "extra")
    }
    manifest.update(
        features=list(FEATURES),
        count=count,
        shards=shards,
        num_skipped=len(skipped),
        skipped=skipped,
        num_notes=num_notes,
        notes=notes,
        arrays=sorted(arrays or set(ARRAYS)),
    )
    _write_json_atomic(folder / MANIFEST, manifest)
    extra = plan.get("extra", {})
    horizons = f"{plan['history_steps']} history + {plan['future_steps']} future steps at {plan['time_step']} s"
    if extra.get("horizon_rules"):
        horizons += (f"; 'now' by {extra['horizon_rules']}; scenario lengths {extra.get('scenario_lengths')}: "
                     f"{extra.get('shorter_history', 0)} with a shorter history and {extra.get('shorter_future', 0)} "
                     f"with a shorter future (padded as invalid), {extra.get('cut_history', 0) + extra.get('cut_future', 0)} cut")
        if extra.get("short_history"):
            horizons += f"; {extra['short_history']} with fewer than 5 history steps (see the warning)"
    return CacheSummary(folder, count, skipped, len(shards), 0, notes=notes, num_notes=num_notes, horizons=horizons)


def _digest(names: list[str]) -> str:
    """A short digest of the item names, over their bytes: a file name that is not UTF-8 reaches
    Python as surrogate escapes, which ``str.encode()`` refuses (it aborted whole conversions)."""
    import hashlib

    return hashlib.sha256(b"\n".join(name_bytes(name) for name in names)).hexdigest()[:16]


def name_bytes(name: str) -> bytes:
    """The bytes of a (file) name: the file system's own bytes for a name read from a folder, UTF-8
    for valid text, whatever else it holds escaped (never an error)."""
    try:
        return os.fsencode(name)
    except UnicodeEncodeError:  # a lone surrogate that is no escaped byte
        return name.encode("utf-8", "backslashreplace")


def safe_name(text: str) -> str:
    """``text`` fit to print and to store in JSON: the bytes of a name that is not UTF-8 shown as
    ``\\xff`` escapes (as ``repr`` of its bytes shows them); valid text unchanged."""
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return name_bytes(text).decode("utf-8", "backslashreplace")


def _progress(total: int, initial: int, desc: str, enabled: bool):
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, desc=desc, unit="shard", disable=not enabled)


def count_argument(text: str) -> int:
    """``argparse`` type of the counts a conversion needs at least one of (``--workers``,
    ``--max-agents``, ``--max-polylines``): ``-3`` is refused while the arguments are parsed."""
    import argparse

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def recover_swaps(folder: Path) -> None:
    """Finish a shard swap a kill interrupted: a shard renamed aside but not yet replaced goes back."""
    for old in folder.glob(".shard_*.old-*"):
        final = folder / old.name[1:].split(".old-")[0]
        try:
            if final.exists():
                shutil.rmtree(old)
            else:
                os.rename(old, final)
        except OSError:  # a read-only cache: left for a run that can write
            pass


def replace_shard_arrays(
    cache: ScenarioCache, compute: Callable[[dict[str, np.ndarray]], dict[str, np.ndarray]], record: dict[str, Any],
    remove: Sequence[str] = (),
) -> None:
    """Add or replace several arrays of every shard, all of one shard in one atomic step.

    Each shard is rebuilt beside itself (unchanged files hard-linked, new ones written, ``meta.json``
    with new checksums and ``record``, e.g. the labelling parameters), then swapped in by two renames;
    a kill leaves either the old or the new shard, never a mix (``recover_swaps`` undoes a half swap).
    After each swap the manifest records the shard's ``label_digest(record)`` (atomically); written
    last, it lists the arrays and ``record`` as ``labels``. A run killed part-way leaves shards whose
    labels disagree, which ``ScenarioCache`` refuses (``label_problems``) until a run completes.
    ``remove``: label arrays (``LABEL_ARRAYS``) dropped from every shard in the same step (those of
    an earlier labelling that this one does not make); the manifest stops listing them before the
    first swap, so a run killed part-way never lists an array that a swapped shard lacks. ``compute``
    returns label arrays only: the others (``ARRAYS``, ``EGO_ARRAYS``) are the conversion's and are kept.
    Under the folder's lock: a second run at the same time is a ``CacheError``.
    """
    unknown = sorted(set(remove) - set(LABEL_ARRAYS))
    if unknown:  # the conversion's arrays (ARRAYS, EGO_ARRAYS) cannot be made again by a re-labelling
        raise ValueError(f"{cache.path}: only the occlusion label arrays {LABEL_ARRAYS} can be removed, not {unknown}")
    with _folder_lock(cache.path, what="re-labelling (rmp label-occlusion)"):
        _replace_shard_arrays(cache, compute, record, set(remove))


def _replace_shard_arrays(cache: ScenarioCache, compute, record: dict[str, Any], remove: set[str]) -> None:
    manifest = _read_json(cache.path / MANIFEST)  # as it is now, under the lock
    entries = {entry["name"]: entry for entry in manifest["shards"]}
    digest = label_digest(record)
    names: set[str] = set()
    if remove & set(manifest["arrays"]) or remove & set(cache.arrays):
        manifest["arrays"] = [name for name in manifest["arrays"] if name not in remove]
        _write_json_atomic(cache.path / MANIFEST, manifest)
        cache.arrays = [name for name in cache.arrays if name not in remove]  # not read from the shards any more
        cache._maps.clear()
    for folder, arrays in zip(cache.shard_folders(), cache.shard_arrays()):
        values = compute(arrays)
        if set(values) - set(LABEL_ARRAYS):
            raise ValueError(f"{folder}: arrays {sorted(set(values) - set(LABEL_ARRAYS))} computed; a re-labelling "
                             f"writes only the occlusion label arrays {LABEL_ARRAYS} (the others come from the conversion)")
        if set(values) & remove:
            raise ValueError(f"{folder}: arrays {sorted(set(values) & remove)} both computed and removed")
        names |= set(values)
        tmp = folder.with_name(f".{folder.name}.swap-{os.getpid()}")
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        for item in folder.iterdir():
            if item.name == "meta.json" or item.name.endswith(".npy") and (item.stem in values or item.stem in remove):
                continue
            try:
                os.link(item, tmp / item.name)
            except OSError:  # a filesystem without hard links
                shutil.copy2(item, tmp / item.name)
        for name, array in values.items():
            with open(tmp / f"{name}.npy", "wb") as handle:
                np.save(handle, np.ascontiguousarray(array), allow_pickle=False)
                handle.flush()
                os.fsync(handle.fileno())
        meta = json.loads((folder / "meta.json").read_text())
        meta["arrays"] = sorted((set(meta["arrays"]) | set(values)) - remove)
        files = meta.get("files")
        if files is not None:
            files.update({name: file_record(tmp / f"{name}.npy") for name in values})
            for name in remove:
                files.pop(name, None)
        meta["labels"] = record
        _write_json_atomic(tmp / "meta.json", meta)
        _fsync_dir(tmp)
        aside = folder.with_name(f".{folder.name}.old-{os.getpid()}")
        os.rename(folder, aside)
        os.rename(tmp, folder)
        _fsync_dir(folder.parent)
        shutil.rmtree(aside)
        entries[folder.name]["labels"] = digest
        _write_json_atomic(cache.path / MANIFEST, manifest)
    manifest["arrays"] = sorted((set(manifest["arrays"]) | names) - remove)
    manifest["labels"] = record
    _write_json_atomic(cache.path / MANIFEST, manifest)
