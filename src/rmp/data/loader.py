"""Batches of scenarios from a cache: a torch Dataset and a Lightning DataModule.

A batch is a dict of tensors, all in each scenario's scene frame (see ``rmp.scenario``):

=================  ======================  ==================================================
key                shape / dtype           meaning
=================  ======================  ==================================================
agent_states       [B, N, T, F] float32    FEATURES per cell; zero where not valid
agent_valid        [B, N, T] bool          the cell exists in the data
agent_type         [B, N] int64            AgentType; -1 for padding rows
agent_mask         [B, N] bool             the row is a real agent (some valid cell)
scored             [B, N] bool             agents the benchmark scores
focal_index        [B] int64               always 0: the focal agent comes first
ego_index          [B] int64               the ego's row (1 unless the ego is the focal)
map_points         [B, S, P, 2] float32    polylines, nearest first
map_valid          [B, S, P] bool
map_type           [B, S] int64            PolylineType; -1 for padding
frame              [B, 3] float64          scene frame in the source frame (x, y, theta)
index              [B] int64               row in the cache
history_steps      [B] int64               T = history_steps + future_steps
visibility         [B, N, T] int8          only when the cache has occlusion labels (``observer``'s view)
occlusion_ego      [B] int64               whose view the labels take (may be >= N: cut off; -1: a view
                                           without observer, its labels all UNKNOWN)
follows_ego        [B, N] bool             only when the cache has it (SUMO ``--ego interacting``): the
                                           agent follows the ego in lane at the last history step; False
                                           for padding. For scoring only: never a model input
ego_rule           [B] int64               only when the cache has it (the same caches): what chose the
                                           ego, an index into ``rmp.data.sumo.EGO_RULES``. For scoring only
=================  ======================  ==================================================

Rows are ordered in the cache already (focal, ego, then nearest to the focal at its last observed
step; polylines nearest first), so taking the first N agents and S polylines is the nearest-first
selection. Batches are gathered with one vectorised read per shard (``__getitems__``).
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import threading
import warnings
from pathlib import Path
from typing import Any, Sequence

import lightning as L
import numpy as np
import torch
from lightning.fabric.utilities.seed import pl_worker_init_function
from torch.utils.data import DataLoader, Dataset, Sampler

from rmp.data.cache import CacheError, ScenarioCache

_AGENT_ARRAYS = ("states", "valid", "agent_type", "scored")


class ScenarioDataset(Dataset):
    """Scenarios of one cache, cut to ``max_agents`` agents and ``max_polylines`` polylines.

    ``observer``: which view of the occlusion labels ``visibility`` / ``occlusion_ego`` hold, 0..V-1
    (``ScenarioCache.observers``; views 1.. from ``rmp label-occlusion --observers V``); ``None``:
    the cache's ``visibility``, which is view 0."""

    def __init__(
        self, cache: ScenarioCache | str | os.PathLike, max_agents: int = 16, max_polylines: int = 128,
        observer: int | None = None,
    ):
        self.cache = cache if isinstance(cache, ScenarioCache) else ScenarioCache(cache)
        if max_agents < 1 or max_polylines < 1:
            raise ValueError(f"max_agents and max_polylines must be >= 1, got {max_agents}, {max_polylines}")
        if observer is not None:
            views = self.cache.observers
            if isinstance(observer, bool) or not isinstance(observer, (int, np.integer)) or not 0 <= observer < views:
                held = f"{views} views (observers 0..{views - 1})" if views else "no occlusion labels"
                raise ValueError(f"{self.cache.path}: observer {observer!r} out of range: the cache holds {held}; "
                                 "more views come from `rmp label-occlusion CACHE --observers V`")
            observer = int(observer)
        self.observer = observer
        self.max_agents = min(max_agents, self.cache.config.max_agents)
        self.max_polylines = min(max_polylines, self.cache.config.max_polylines)
        self.pad_agents = max_agents - self.max_agents
        self.pad_polylines = max_polylines - self.max_polylines
        self.history_steps = self.cache.history_steps
        self.future_steps = self.cache.future_steps
        self.time_step = self.cache.time_step

    def __len__(self) -> int:
        return len(self.cache)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        batch = self.__getitems__([index])
        return {key: value[0] for key, value in batch.items()}

    def __getitems__(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        """Gather a whole batch: one fancy-indexed read per shard touched."""
        indices = np.asarray(indices, dtype=np.int64)
        located = [self.cache.locate(int(i)) for i in indices]
        shards = np.array([s for s, _ in located])
        rows = np.array([r for _, r in located])
        parts: dict[str, list[np.ndarray]] = {}
        order: list[np.ndarray] = []
        for shard in np.unique(shards):
            pick = np.flatnonzero(shards == shard)
            order.append(pick)
            arrays = self.cache._shard(int(shard))
            local = rows[pick]
            n, s = self.max_agents, self.max_polylines
            gathered = {
                "states": arrays["states"][local, :n],
                "valid": arrays["valid"][local, :n],
                "agent_type": arrays["agent_type"][local, :n],
                "scored": arrays["scored"][local, :n],
                "ego_index": arrays["ego_index"][local],
                "map_points": arrays["map_points"][local, :s],
                "map_valid": arrays["map_valid"][local, :s],
                "map_type": arrays["map_type"][local, :s],
                "frame": arrays["frame"][local],
            }
            if self.observer:  # a view other than 0: labels and observers of that view only
                gathered["visibility"] = self._views(int(shard), arrays, "visibility_views")[local, self.observer, :n]
                gathered["occlusion_ego"] = self._views(int(shard), arrays, "occlusion_egos")[local, self.observer]
            else:
                if "visibility" in arrays:
                    gathered["visibility"] = arrays["visibility"][local, :n]
                if "occlusion_ego" in arrays:
                    gathered["occlusion_ego"] = arrays["occlusion_ego"][local]
            if "follows_ego" in arrays:
                gathered["follows_ego"] = arrays["follows_ego"][local, :n]
            if "ego_rule" in arrays:
                gathered["ego_rule"] = arrays["ego_rule"][local]
            self._require_finite(int(shard), local, gathered)
            for key, value in gathered.items():
                parts.setdefault(key, []).append(value)
        inverse = np.argsort(np.concatenate(order), kind="stable")
        data = {key: np.concatenate(values)[inverse] for key, values in parts.items()}
        return self._to_tensors(data, indices)

    def _views(self, shard: int, arrays: dict[str, np.ndarray], name: str) -> np.ndarray:
        """A shard's view array, with as many views as the cache says (a cache opened without label
        checks may hold shards of different labellings)."""
        views = arrays.get(name)
        if views is None or views.shape[1] != self.cache.observers:
            folder = self.cache.shard_folders()[shard]
            found = "none" if views is None else f"{views.shape[1]} views"
            raise CacheError(f"{folder / (name + '.npy')}: {found}, the cache's labels have {self.cache.observers}; "
                             f"shards of different labellings: run `rmp data verify {self.cache.path}`")
        return views

    def _require_finite(self, shard: int, local: np.ndarray, gathered: dict[str, np.ndarray]) -> None:
        """A NaN or infinity in a shard (damage, or a cache from an older reader) never reaches a model."""
        for name in ("states", "map_points", "frame"):
            values = gathered[name]
            finite = np.isfinite(values.reshape(len(values), -1)).all(axis=1)
            if not finite.all():
                row = int(local[np.flatnonzero(~finite)[0]])
                folder = self.cache.shard_folders()[shard]
                raise CacheError(f"{folder / (name + '.npy')}: row {row} holds NaN or infinite values "
                                 f"({int((~finite).sum())} of {len(values)} rows in this batch); convert the data again")

    def _to_tensors(self, data: dict[str, np.ndarray], indices: np.ndarray) -> dict[str, torch.Tensor]:
        pad_n, pad_s = self.pad_agents, self.pad_polylines

        def pad(array: np.ndarray, amount: int, value: float | int | bool = 0) -> np.ndarray:
            if amount == 0:
                return array
            widths = [(0, 0), (0, amount)] + [(0, 0)] * (array.ndim - 2)
            return np.pad(array, widths, constant_values=value)

        valid = pad(data["valid"], pad_n, False)
        batch = {
            "agent_states": torch.from_numpy(pad(data["states"], pad_n).astype(np.float32)),
            "agent_valid": torch.from_numpy(valid),
            "agent_type": torch.from_numpy(pad(data["agent_type"], pad_n, -1).astype(np.int64)),
            "agent_mask": torch.from_numpy(valid.any(axis=-1)),
            "scored": torch.from_numpy(pad(data["scored"], pad_n, False)),
            "focal_index": torch.zeros(len(indices), dtype=torch.int64),
            "ego_index": torch.from_numpy(data["ego_index"].astype(np.int64)),
            "map_points": torch.from_numpy(pad(data["map_points"], pad_s).astype(np.float32)),
            "map_valid": torch.from_numpy(pad(data["map_valid"], pad_s, False)),
            "map_type": torch.from_numpy(pad(data["map_type"], pad_s, -1).astype(np.int64)),
            "frame": torch.from_numpy(data["frame"].astype(np.float64)),
            "index": torch.from_numpy(indices.copy()),
            "history_steps": torch.full((len(indices),), self.history_steps, dtype=torch.int64),
        }
        if "visibility" in data:
            batch["visibility"] = torch.from_numpy(pad(data["visibility"], pad_n, -1).astype(np.int8))
        if "occlusion_ego" in data:
            batch["occlusion_ego"] = torch.from_numpy(data["occlusion_ego"].astype(np.int64))
        if "follows_ego" in data:
            batch["follows_ego"] = torch.from_numpy(pad(data["follows_ego"], pad_n, False).astype(bool))
        if "ego_rule" in data:
            batch["ego_rule"] = torch.from_numpy(data["ego_rule"].astype(np.int64))
        # an ego cut off by max_agents (only if max_agents == 1) falls back to the focal row
        batch["ego_index"] = torch.where(batch["ego_index"] < self.max_agents, batch["ego_index"], 0)
        return batch


def collate(batch: Any) -> dict[str, torch.Tensor]:
    """Batches already come whole from ``__getitems__``; single samples are stacked."""
    if isinstance(batch, dict):
        return batch
    return {key: torch.stack([sample[key] for sample in batch]) for key in batch[0]}


class EpochShuffle(Sampler[int]):
    """A random order that depends only on (seed, epoch), so a resumed run sees the same batches.

    Lightning calls ``set_epoch`` at the start of every epoch (and wraps this sampler for DDP).
    ``seek(epoch, start)``: the next pass of ``epoch`` begins at sample ``start`` of its order (a run
    resumed in the middle of an epoch goes on with the samples it had not trained on) and wraps round
    to the ones before, so a pass keeps an epoch's length, which Lightning and its DDP wrapper count
    on; Lightning ends the resumed epoch after the batches that were left.
    """

    def __init__(self, size: int, seed: int = 0):
        self.size, self.seed, self.epoch, self.start = size, seed, 0, 0

    def seek(self, epoch: int, start: int = 0) -> None:
        self.epoch, self.start = int(epoch), int(start) % max(self.size, 1)

    def set_epoch(self, epoch: int) -> None:
        if epoch != self.epoch:
            self.start = 0  # a position belongs to its epoch
        self.epoch = epoch

    def __len__(self) -> int:
        return self.size

    def __iter__(self):
        generator = torch.Generator().manual_seed(self.seed * 100_003 + self.epoch)
        order = torch.randperm(self.size, generator=generator)
        return iter(order.roll(-self.start).tolist())


def _worker_init(worker_id: int) -> None:
    """Loader workers leave SIGINT and SIGTERM to the main process, which saves and ends them: a
    scheduler signals the whole process group, a terminal's Ctrl+C the foreground group, and a worker
    that died of it would fail the main process before it could save. A SIGTERM from the process
    that started the worker (how torch and ``multiprocessing`` end workers, at exit too) still ends it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if hasattr(signal, "sigwaitinfo"):  # who sent a signal is only known to a thread waiting for it
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
        parent = multiprocessing.parent_process()
        starter = parent.pid if parent is not None else os.getppid()
        threading.Thread(target=_exit_on_sigterm_from, args=(starter,), daemon=True, name="sigterm").start()
    else:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
    if os.environ.get("PL_SEED_WORKERS") == "1":  # what Lightning adds to a loader without a worker_init_fn
        pl_worker_init_function(worker_id)


def _exit_on_sigterm_from(starter: int) -> None:
    while True:
        if signal.sigwaitinfo({signal.SIGTERM}).si_pid == starter:
            os._exit(0)


def make_loader(
    dataset: Dataset,
    batch_size: int,
    shuffle: bool,
    seed: int = 0,
    workers: int = 0,
    drop_last: bool = False,
) -> DataLoader:
    return DataLoader(
        dataset,
        batch_size=batch_size,
        sampler=EpochShuffle(len(dataset), seed) if shuffle else None,
        num_workers=workers,
        collate_fn=collate,
        drop_last=drop_last,
        persistent_workers=workers > 0,
        pin_memory=False,
        worker_init_fn=_worker_init if workers > 0 else None,
    )


def trained_position(trainer: L.Trainer) -> tuple[int, int]:
    """(epoch, training batches of it done per process) where Lightning goes on from a checkpoint
    written now: within an epoch (its validation included) the batches processed; once an epoch has
    ended (``trainer.current_epoch``, the checkpoint's ``epoch``, already counts it), the next one."""
    epochs = trainer.fit_loop.epoch_progress.current
    if epochs.started > epochs.processed:
        return epochs.processed, trainer.fit_loop.epoch_loop.batch_progress.current.processed
    return epochs.processed, 0


class ScenarioDataModule(L.LightningDataModule):
    """train / val / test caches under one root (``root/train``, ``root/val``, ``root/test``)."""

    def __init__(
        self,
        root: str | os.PathLike,
        batch_size: int = 32,
        eval_batch_size: int | None = None,
        max_agents: int = 16,
        max_polylines: int = 128,
        workers: int = 2,
        seed: int = 0,
        limit_train: int | None = None,
        limit_order: str = "first",
    ):
        super().__init__()
        if limit_order not in LIMIT_ORDERS:
            raise ValueError(f"data.limit_order must be one of {LIMIT_ORDERS}, got {limit_order!r}")
        self.limit_order = limit_order
        self.root = Path(root)
        self.batch_size = batch_size
        self.eval_batch_size = eval_batch_size or batch_size
        self.max_agents = max_agents
        self.max_polylines = max_polylines
        self.workers = workers
        self.seed = seed
        self.limit_train = limit_train
        self._sets: dict[str, ScenarioDataset] = {}
        self._resume_order: dict[str, int] | None = None  # from a checkpoint (load_state_dict)

    def dataset(self, split: str) -> ScenarioDataset:
        if split not in self._sets:
            # a missing split: ScenarioCache's error names the command that makes it
            self._sets[split] = ScenarioDataset(self.root / split, self.max_agents, self.max_polylines)
        return self._sets[split]

    def _subset(self, dataset: ScenarioDataset, limit: int | None) -> Dataset:
        if limit is None or limit >= len(dataset):
            return dataset
        return _Subset(dataset, limit, self.limit_order)

    def train_dataloader(self) -> DataLoader:
        data = self._subset(self.dataset("train"), self.limit_train)
        loader = make_loader(data, self.batch_size, shuffle=True, seed=self.seed, workers=self.workers, drop_last=True)
        if self._resume_order is not None:  # before the first pass: workers draw their indices at once
            loader.sampler.seek(self._resume_order["epoch"], self._resume_order["start"])
        elif self.trainer is not None and self.trainer.ckpt_path:
            warnings.warn(f"{self.trainer.ckpt_path}: holds no training order position (a checkpoint from an older rmp); "
                          "the resumed epoch may repeat or skip batches, so the run differs from one not stopped", stacklevel=2)
        return loader

    def state_dict(self) -> dict[str, Any]:
        """The training order's position, in every checkpoint Lightning writes: the epoch and the
        samples of it trained (a mid-epoch stop), so a resumed run trains the batches that were left."""
        if self.trainer is None:
            return {}
        epoch, batches = trained_position(self.trainer)
        return {"train_order": {"epoch": epoch, "start": batches * self.batch_size * self.trainer.world_size}}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self._resume_order = state.get("train_order")

    def val_dataloader(self) -> DataLoader:
        return make_loader(self.dataset("val"), self.eval_batch_size, shuffle=False, workers=self.workers)

    def test_dataloader(self) -> DataLoader:
        return make_loader(self.dataset("test"), self.eval_batch_size, shuffle=False, workers=self.workers)

    def predict_dataloader(self) -> DataLoader:
        return self.test_dataloader()


LIMIT_ORDERS = ("first", "spread")
SPREAD_SEED = 20_261_224  # one permutation for every run: the sets of every size and seed are nested


def limited_indices(size: int, limit: int, order: str = "first") -> np.ndarray:
    """The ``limit`` scenarios of a dataset of ``size`` a limited training set reads, in cache order:
    ``first``, the first ones (a cache stores whole simulation runs or recordings one after another,
    so a small set comes from few of them); ``spread``, the first ``limit`` of one fixed permutation,
    so every set is spread over the whole split and the smaller sets lie inside the larger ones."""
    if order == "first":
        return np.arange(limit)
    return np.sort(np.random.default_rng(SPREAD_SEED).permutation(size)[:limit])


class _Subset(Dataset):
    """``limit`` scenarios of a dataset (``limited_indices``), keeping batched reads."""

    def __init__(self, dataset: ScenarioDataset, limit: int, order: str = "first"):
        self.dataset, self.limit = dataset, limit
        self.indices = limited_indices(len(dataset), limit, order)

    def __len__(self) -> int:
        return self.limit

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.dataset[int(self.indices[index])]

    def __getitems__(self, indices: Sequence[int]) -> dict[str, torch.Tensor]:
        return self.dataset.__getitems__(self.indices[np.asarray(indices, dtype=np.int64)].tolist())
