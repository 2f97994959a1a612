"""The ``rmp`` command.

Each command lives in the module that does the work, as two functions: ``add_arguments(parser)``
and ``run(args) -> exit code``. Only the chosen command's module is imported, so ``rmp --help``
stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
import warnings
from pathlib import Path

# (command path, module, help)
COMMANDS: list[tuple[tuple[str, ...], str, str]] = [
    (("data", "sumo"), "rmp.data.sumo", "simulate the embedded SUMO benchmark into train/val/test caches"),
    (("data", "convert"), "rmp.data.readers", "convert a real dataset on disk into a cache"),
    (("data", "info"), "rmp.data.info", "counts, horizons and histograms of a cache"),
    (("data", "verify"), "rmp.data.cache:verify", "check a cache: manifest schema, shard sizes, checksums and shapes"),
    (("data", "split"), "rmp.data.split", "cut one cache into train / val / test caches (by log, seeded)"),
    (("label-occlusion",), "rmp.occlusion", "ray-trace visibility labels into a cache"),
    (("pretrain",), "rmp.training.commands:pretrain", "random-mask pretraining"),
    (("finetune",), "rmp.training.commands:finetune", "fine-tune a pretrained encoder on a task"),
    (("train",), "rmp.training.commands:train", "train a task model from scratch (the baseline)"),
    (("evaluate",), "rmp.evaluation.evaluate", "metrics of a checkpoint on a split (table + JSON)"),
    (("predict",), "rmp.evaluation.predict", "predictions of a checkpoint, in the source frame"),
    (("slim",), "rmp.training.checkpoints:slim", "a checkpoint without optimiser state, to ship (loads, predicts; cannot resume)"),
    (("export",), "rmp.export", "a motion-prediction checkpoint as a checked torch.export program (.pt2)"),
    (("demo",), "rmp.demo", "the whole study on a small SUMO benchmark (about 13 minutes on 2 idle CPU cores; --preset tiny under 1)"),
    (("experiment",), "rmp.experiments.runner", "a seeded study of configs/experiments (results/NAME/*.json; --report, --quick)"),
    (("plot", "scene"), "rmp.plots.scene", "a scenario: map, history, future, boxes, ego"),
    (("plot", "masks"), "rmp.plots.masks", "pretraining profiles or task masks on a scenario"),
    (("plot", "occlusion"), "rmp.plots.occlusion", "occupancy grid, seen / hidden cells, occluded agents"),
    (("plot", "predictions"), "rmp.plots.predictions", "history, ground truth and the K predictions"),
    (("config", "show"), "rmp.training.config:show", "the merged run config (defaults, --config files, key=value) as YAML"),
]


def _load(target: str):
    module_name, _, prefix = target.partition(":")
    module = importlib.import_module(module_name)
    if prefix:
        return getattr(module, f"{prefix}_add_arguments"), getattr(module, f"{prefix}_run")
    return module.add_arguments, module.run


def version() -> str:
    """The installed distribution's version; ``rmp.__version__`` where there is none (the source tree on ``sys.path``)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as installed

    try:
        return installed("rmp")
    except PackageNotFoundError:
        from rmp import __version__

        return __version__


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, dict[tuple[str, ...], argparse.ArgumentParser]]:
    parser = argparse.ArgumentParser(prog="rmp", description="Random-mask pretraining for motion prediction.")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    parser.add_argument("--version", action="version", version=f"rmp {version()}", help="the installed rmp version, then exit")
    parser.add_argument("--debug", action="store_true",
                        help="on an error, the exception with its traceback (and a loader worker's) instead of one line")
    groups: dict[tuple[str, ...], argparse._SubParsersAction] = {(): parser.add_subparsers(dest="command", metavar="COMMAND")}
    leaves: dict[tuple[str, ...], argparse.ArgumentParser] = {}
    words = [w for w in argv if not w.startswith("-")]
    for path, target, help_text in COMMANDS:
        for depth in range(1, len(path)):
            prefix = path[:depth]
            if prefix not in groups:
                sub = groups[prefix[:-1]].add_parser(prefix[-1], help=f"{prefix[-1]} commands")
                sub.set_defaults(_group=sub)  # `rmp data` alone prints the help of `rmp data`
                groups[prefix] = sub.add_subparsers(dest=f"command_{depth}", metavar="COMMAND")
        leaf = groups[path[:-1]].add_parser(path[-1], help=help_text, description=help_text)
        leaf.set_defaults(_target=target)
        leaves[path] = leaf
        if tuple(words[: len(path)]) == path:
            add_arguments, _ = _load(target)
            add_arguments(leaf)
    return parser, leaves


# the errors whose messages name the file and the problem (rmp raises these: CacheError,
# CheckpointError, ExportError, ConfigError... are subclasses); any other class is named as well
CLEAR_ERRORS = (OSError, ValueError, RuntimeError)
WORKER_TRACEBACK = "Original Traceback (most recent call last):"


class UsageError(ValueError):
    """Arguments that parse but cannot be carried out (``--index 999`` of 32 scenarios): exit 2, as
    argparse's own usage errors."""


def add_data_arguments(parser: argparse.ArgumentParser, split: str = "test", data_help: str | None = None) -> None:
    """``--data ROOT --split NAME``, the one way every command that reads a dataset names it: the
    cache folder ``ROOT/NAME``, as ``rmp data sumo ROOT`` and ``rmp data convert ... ROOT/NAME`` write it."""
    parser.add_argument("--data", type=Path, required=True, metavar="ROOT",
                        help=data_help or "data root holding one cache folder per split (ROOT/train, ROOT/val, ROOT/test)")
    parser.add_argument("--split", default=split, metavar="NAME", help="the split to read: the cache ROOT/NAME (default %(default)s)")


def describe(error: Exception) -> str:
    """The text after ``rmp: error:``: a clear error's message as it is; an error a data loader
    worker raised without the worker's traceback (torch puts it into the message); any other class
    by name (``KeyError: 'time_step'``), with the advice to rerun with ``--debug``."""
    text = str(error.args[0]) if isinstance(error, KeyError) and len(error.args) == 1 else str(error)
    head, marker, rest = text.partition(WORKER_TRACEBACK)
    if marker:
        # the traceback's frames are indented; the worker's own exception is what follows the last of them
        lines = rest.splitlines()
        last = max((i for i, line in enumerate(lines) if line.startswith(" ")), default=-1)
        name, colon, message = "\n".join(lines[last + 1 :]).strip().partition(": ")
        if colon and all(part.isidentifier() for part in name.split(".")):
            name = name.rsplit(".", 1)[-1]
        else:
            name, message = "", name + colon + message
        clear = isinstance(error, CLEAR_ERRORS) and type(error).__name__ == name
        text = (message if clear else f"{name}: {message}" if name else message) or head.strip()
        return f"{text} (raised in a data loader worker; --debug shows where)"
    if isinstance(error, CLEAR_ERRORS):
        return text or type(error).__name__
    return f"{type(error).__name__}: {text} (unexpected; rerun with --debug for the traceback)" if text else type(error).__name__


def main(argv: list[str] | None = None) -> int:
    """Run one command. Every failure ends as ``rmp: error: <what>`` and exit 1 (130 on Ctrl-C;
    argparse's usage errors exit 2); ``--debug`` lets the exception through with its traceback."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from rmp.threads import set_wait_policy

    set_wait_policy()  # before any command imports torch: OpenMP reads it once (rmp.threads)
    # a deprecation inside Lightning itself, printed on every run; nothing a user can act on
    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    debug = "--debug" in argv
    try:
        parser, _ = build_parser(argv)
        args = parser.parse_args(argv)
        debug = args.debug
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s")
        target = getattr(args, "_target", None)
        if target is None:
            getattr(args, "_group", parser).print_help()
            return 2
        _, run = _load(target)
        return int(run(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Exception as error:  # whatever the class: one line, no traceback (SystemExit passes: argparse's exit 2)
        if debug:
            raise
        print(f"rmp: error: {describe(error)}", file=sys.stderr)
        return 2 if isinstance(error, UsageError) else 1


if __name__ == "__main__":
    sys.exit(main())
