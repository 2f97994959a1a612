"""The scenario cache: shards of fixed-shape arrays plus a manifest.

Layout of one cache folder (one split)::

    plan.json            what is being built (source, config, work units); fixed at the first run
    manifest.json        written last: format version, horizons, features, counts, shards, skips
    shard_00000/         one folder per shard, renamed into place only when complete
        states.npy  valid.npy  agent_type.npy  ...   (see ``ARRAYS``; optional: ``OPTIONAL_ARRAYS``,
                     the occlusion labels ``LABEL_ARRAYS`` and SUMO's ``EGO_ARRAYS``)
        meta.json    count and the items skipped in this shard, with reasons
    .lock                the running conversion's pid; the kernel frees the lock however it ends
    .work/               scratch of the running conversion (SUMO's simulation files); the next run empties it

Conversion runs work units (files, simulation runs...) on several processes; each shard is
written into a temporary folder and renamed into place, so a killed writer never leaves a shard
that reads as valid, and a rerun converts only the missing shards. Reading memory-maps the arrays.

One module per step, in the order a scenario goes through them:

* ``encoding``: one ``Scenario`` -> one row of arrays (value checks, nearest agents, map ranking)
* ``shards``: writing (workers, atomic shards, the folder lock, resume, the manifest at the end)
* ``manifest``: what a folder holds and how it is checked (schema, file checksums, label digests)
* ``reader``: ``ScenarioCache``, the memory-mapped view training and evaluation read
* ``verify``: ``rmp data verify``
"""

from rmp.data.cache.encoding import (
    BOUND_UNITS,
    BOUNDS,
    FLOAT32_MAX,
    FOCAL_RADIUS,
    CacheConfig,
    bound_text,
    check_values,
    ego_arrays,
    encode,
    rank_polylines,
)
from rmp.data.cache.manifest import (
    ARRAYS,
    EGO_ARRAYS,
    FORMAT_VERSION,
    INTERRUPTED_LABELLING,
    LABEL_ARRAYS,
    MANIFEST,
    MANIFEST_KEYS,
    OPTIONAL_ARRAYS,
    OPTIONAL_MANIFEST_KEYS,
    PLAN,
    SHARD_NAME,
    VIEW_ARRAYS,
    CacheError,
    check_shard,
    file_record,
    label_digest,
    label_problems,
    validate_manifest,
)
from rmp.data.cache.reader import SPLIT_NAMES, ScenarioCache, no_cache_error
from rmp.data.cache.shards import (
    LOCK,
    MAX_NOTES,
    WORK,
    CacheSummary,
    ConvertFn,
    Skip,
    count_argument,
    finalize,
    name_bytes,
    recover_swaps,
    replace_shard_arrays,
    safe_name,
    shard_name,
    work_folder,
    write_cache,
    write_shard,
)
from rmp.data.cache.verify import verify_add_arguments, verify_cache, verify_run

__all__ = [
    "ARRAYS", "BOUNDS", "BOUND_UNITS", "EGO_ARRAYS", "FLOAT32_MAX", "FOCAL_RADIUS", "FORMAT_VERSION",
    "INTERRUPTED_LABELLING", "LABEL_ARRAYS", "LOCK", "MANIFEST", "MANIFEST_KEYS", "MAX_NOTES", "OPTIONAL_ARRAYS",
    "OPTIONAL_MANIFEST_KEYS", "PLAN", "SHARD_NAME", "SPLIT_NAMES", "VIEW_ARRAYS", "WORK", "CacheConfig", "CacheError",
    "CacheSummary", "ConvertFn", "ScenarioCache", "Skip", "bound_text", "check_shard", "check_values", "count_argument",
    "ego_arrays", "encode", "file_record", "finalize", "label_digest", "label_problems", "name_bytes", "no_cache_error",
    "rank_polylines", "recover_swaps", "replace_shard_arrays", "safe_name", "shard_name", "validate_manifest",
    "verify_add_arguments", "verify_cache", "verify_run", "work_folder", "write_cache", "write_shard",
]  # fmt: skip
