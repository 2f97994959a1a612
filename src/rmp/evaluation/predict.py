"""``rmp predict``: a task checkpoint's predictions on a split, in the source frame: the raw arrays
(.npz) or, with ``--submission``, a leaderboard file (``rmp.submission``)."""

from __future__ import annotations

import argparse
import warnings
from pathlib import Path

import numpy as np

from rmp.cli import UsageError, add_data_arguments
from rmp.data.loader import ScenarioDataset
from rmp.evaluation.predictions import add_inference_arguments, collect_predictions, compile_network, set_inference_precision, set_threads
from rmp.scenario import to_source_frame
from rmp.scene_modes import decode_every_row, scene_level
from rmp.training.checkpoints import load_module
from rmp.training.config import inference_device


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("checkpoint", type=Path, help="a finetune or scratch checkpoint")
    add_data_arguments(parser)
    parser.add_argument("--out", type=Path, default=None,
                        help="an .npz file of the raw arrays (default reports/predict/CKPT_SPLIT.npz); with --submission "
                             "the submission file instead (.parquet for argoverse2*, .json for nuscenes; default "
                             "reports/predict/CKPT_SPLIT_SUBMISSION.parquet|json), and no .npz")
    parser.add_argument("--batch-size", type=int, default=64, help="scenarios per forward pass (default %(default)s)")
    parser.add_argument("--scene-modes", action="store_true",
                        help="a marginal model's predictions as K scene-level hypotheses of every scored agent "
                             "(probabilities [B, K]; rmp.scene_modes), e.g. for a multi-world benchmark")
    parser.add_argument("--submission", choices=["argoverse2", "argoverse2-multiagent", "nuscenes"], default=None,
                        help="write a leaderboard file (docs/submissions.md): argoverse2: the single-agent challenge's "
                             "parquet (focal track, top 6 modes); argoverse2-multiagent: the multi-world parquet (scored "
                             "tracks, top 6 scene modes; a marginal model needs --scene-modes); nuscenes: the prediction "
                             "challenge's JSON (focal agent, top 25 modes, 12 keyframes at 2 Hz)")
    add_inference_arguments(parser)


def default_predictions_path(checkpoint: Path, split: str, submission: str | None = None) -> Path:
    """``reports/predict/<checkpoint>_<split>.npz``, or with ``--submission`` the leaderboard file's
    own suffix: ``reports/predict/<checkpoint>_<split>_<format>.parquet`` / ``.json``."""
    if submission:
        from rmp.submission import FORMATS

        return Path("reports") / "predict" / f"{checkpoint.stem}_{split}_{submission}{FORMATS[submission]}"
    return Path("reports") / "predict" / f"{checkpoint.stem}_{split}.npz"


def run(args: argparse.Namespace) -> int:
    set_threads(args)
    submission = getattr(args, "submission", None)
    args.out = args.out or default_predictions_path(Path(args.checkpoint), args.split, submission)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if submission:
        from rmp.submission import FORMATS

        if args.out.suffix.lower() != FORMATS[submission]:
            raise UsageError(f"--submission {submission} writes a {FORMATS[submission]} file; --out {args.out} "
                             f"(e.g. --out {args.out.with_suffix(FORMATS[submission])})")
    device = inference_device(args)
    module = load_module(args.checkpoint)
    if module.config["stage"] == "pretrain":
        raise ValueError(f"{args.checkpoint}: a pretraining checkpoint (it reconstructs masked cells); predict with a finetune or scratch run")
    config = module.config
    dataset = ScenarioDataset(args.data / args.split, config["data"]["max_agents"], config["data"]["max_polylines"])
    if len(dataset) == 0:
        raise ValueError(f"{dataset.cache.path}: the {args.split} split holds no scenarios; nothing to predict")
    module.eval()
    set_inference_precision(module, args.precision, args.checkpoint, device)
    if args.scene_modes:
        decode_every_row(module, args.checkpoint)
    if args.compile:
        compile_network(module, args.checkpoint)
    out = collect_predictions(module, dataset, args.batch_size, device=device)
    if args.scene_modes:
        out = scene_level(out, int(config["seed"]))
    frames = out["frame"].numpy()
    scene = out["prediction"].numpy()  # [B, K, N, Tf, 2] in each scene's frame
    # float64 for the submission files (city frames reach kilometres: float32 keeps only ~0.5 mm there)
    source = np.stack([to_source_frame(scene[i].astype(np.float64), frames[i]) for i in range(len(scene))])
    ids, tracks, scored, focal = [], [], [], []
    for index in out["index"].tolist():
        shard, row = dataset.cache.locate(index)
        arrays = dataset.cache._shard(shard)
        ids.append(str(arrays["scenario_id"][row]))
        tracks.append(np.asarray(arrays["track_ids"][row, : scene.shape[2]]))
        scored.append(np.asarray(arrays["scored"][row], dtype=bool))  # [A]: every cached row, to see any cut off
        focal.append(int(arrays["focal_index"][row]))
    tracks = np.stack(tracks)
    if submission:
        from rmp.submission import write_submission

        if submission == "nuscenes" and dataset.cache.manifest.get("source") == "scenarionet":
            warnings.warn("the nuScenes challenge scores the global frame; positions are written in the frame the "
                          "ScenarioNet conversion stored, which some ScenarioNet versions centre on the ego's first "
                          "position (docs/submissions.md)", stacklevel=2)
        what = write_submission(submission, args.out, source, out["probabilities"].numpy(), ids, tracks,
                                time_step=float(module.hparams["time_step"]), focal_index=np.asarray(focal),
                                scored=np.stack(scored))
        print(f"wrote {args.out}: {what}")
        return 0
    tmp = args.out.with_name(args.out.name + ".tmp.npz")
    np.savez(tmp, prediction=source.astype(np.float32), probabilities=out["probabilities"].numpy(), agents=out["agents"].numpy(),
             scenario_id=np.array(ids), track_ids=tracks)
    tmp.replace(args.out)
    print(f"wrote {args.out}: {len(ids)} scenarios, predictions [B, K, N, T, 2] in the source frame")
    return 0
