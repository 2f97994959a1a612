"""``rmp data verify``: every problem of a cache folder (manifest, shard files, shapes, labels)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from rmp.data.cache.manifest import INTERRUPTED_LABELLING, MANIFEST, PLAN, VIEW_ARRAYS, CacheError, check_shard, label_problems
from rmp.data.cache.reader import ScenarioCache


def verify_cache(folder: str | os.PathLike, checksums: bool = True) -> list[str]:
    """Every problem of a cache folder: the manifest against its schema, then each shard's files
    (sizes, checksums), array shapes, with views that view 0 is the shard's ``occlusion_ego``, and
    that ``ego_rule`` / ``ego_episode`` name a rule / an episode kind.
    An empty list: the cache is sound."""
    folder = Path(folder)
    try:
        cache = ScenarioCache(folder, check_labels=False)
    except CacheError as error:
        return [str(error)]
    problems = []
    for index, shard in enumerate(cache.shard_folders()):
        problem = check_shard(shard, checksums)
        if problem is None:
            try:
                arrays = cache._shard(index)
            except CacheError as error:
                problem = str(error)
            else:
                problem = _view_problem(shard, arrays) or _ego_problem(shard, arrays)
        if problem:
            problems.append(problem)
    return problems + label_problems(cache)


def _view_problem(shard: Path, arrays: dict[str, np.ndarray]) -> str | None:
    """Views whose view 0 is not the shard's single-observer labelling (arrays of two labellings)."""
    if VIEW_ARRAYS[1] not in arrays or "occlusion_ego" not in arrays:
        return None
    differ = np.flatnonzero(np.asarray(arrays[VIEW_ARRAYS[1]][:, 0]) != np.asarray(arrays["occlusion_ego"]))
    if len(differ) == 0:
        return None
    return (f"{shard / (VIEW_ARRAYS[1] + '.npy')}: view 0's observer differs from occlusion_ego.npy in {len(differ)} rows "
            f"(first: row {int(differ[0])}): views of another labelling; label the cache again (`rmp label-occlusion`)")


def _ego_problem(shard: Path, arrays: dict[str, np.ndarray]) -> str | None:
    """``ego_rule`` / ``ego_episode`` values that index nothing in ``EGO_RULES`` / ``EPISODE_KINDS``."""
    if "ego_rule" not in arrays:
        return None
    from rmp.data.sumo.egos import EGO_RULES
    from rmp.data.sumo.episodes import EPISODE_KINDS

    for name, low, names in (("ego_rule", 0, EGO_RULES), ("ego_episode", -1, EPISODE_KINDS)):
        values = np.asarray(arrays[name]) if name in arrays else np.zeros(0, np.int8)
        wrong = np.flatnonzero((values < low) | (values >= len(names)))
        if len(wrong):
            return (f"{shard / (name + '.npy')}: {len(wrong)} rows (first: row {int(wrong[0])}, value {int(values[wrong[0]])}) "
                    f"index nothing in {names}; convert the data again")
    return None


def verify_add_arguments(parser) -> None:
    parser.add_argument("path", type=Path, help="a cache folder, or a data root holding several")
    parser.add_argument("--quick", action="store_true", help="sizes and shapes only, no checksums")


def verify_run(args) -> int:
    folders = [args.path] if (args.path / MANIFEST).exists() or (args.path / PLAN).exists() else sorted(
        p.parent for p in args.path.glob(f"*/{MANIFEST}"))
    if not folders:
        raise FileNotFoundError(f"{args.path}: no cache here (no {MANIFEST}, nor in its sub-folders)")
    damaged = relabel = 0
    for folder in folders:
        problems = verify_cache(folder, checksums=not args.quick)
        damaged += any(INTERRUPTED_LABELLING not in problem for problem in problems)
        relabel += any(INTERRUPTED_LABELLING in problem for problem in problems)
        print(f"{folder}: " + ("ok" if not problems else f"{len(problems)} problems"))
        for problem in problems:
            print(f"  {problem}")
    if damaged:
        print("rerun the conversion with the same arguments: damaged shards are rebuilt")
    if relabel:
        print("mixed occlusion labels: run the `rmp label-occlusion` command given above (the conversion does not relabel)")
    return 1 if damaged or relabel else 0
