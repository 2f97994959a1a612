"""Can a joint model's mode probabilities say which mode wins? Retrain only its mode head on frozen features.

AutoBot-Joint's mode head (K learned queries attending to the scene and the map) is trained by the
KL term towards the E-step posterior. This probe freezes a trained task checkpoint, collects what
the head sees (its inputs) and the targets on the first scenes of the train and val caches, and
retrains the head alone, so the head's capacity and its target can be judged apart from the rest of
training. It prints, on the validation scenes, the mean probability given to the scene's
endpoint-best mode (the mode joint minFDE and brier-minFDE use), to the posterior's mode, and how
much the probabilities vary across scenes::

    python benchmarks/mode_head.py models/sumo/autobot_joint_motion_scratch_seed0.ckpt [--target best]

``--target posterior`` (the AutoBots loss) or ``best`` (one-hot on the mode with the least ADE + FDE,
``loss.mode_target=best``). ``--init trained`` starts from the checkpoint's head, ``fresh`` from a
re-initialised one. One thread; a few minutes for the defaults.
"""

from __future__ import annotations

import argparse
import copy
import time

import torch
import torch.nn.functional as F

from rmp.data.loader import ScenarioDataset, make_loader
from rmp.losses.autobot import AutoBotLoss, _mode_ade_fde
from rmp.training.checkpoints import load_module


def collect(module, root: str, split: str, count: int, batch_size: int = 64) -> dict[str, torch.Tensor]:
    """The mode head's inputs and the targets of the first ``count`` scenes of a split."""
    decoder = module.network.decoder
    seen: dict[str, tuple] = {}
    hooks = [decoder.probability_attention.register_forward_pre_hook(lambda _, args: seen.__setitem__("scene", args)),
             decoder.probability_map.register_forward_pre_hook(lambda _, args: seen.__setitem__("map", args))]
    config = module.config["data"]
    dataset = ScenarioDataset(f"{root}/{split}", max_agents=config["max_agents"], max_polylines=config["max_polylines"])
    loader = make_loader(torch.utils.data.Subset(dataset, range(min(count, len(dataset)))), batch_size, shuffle=False, workers=0)
    criterion = AutoBotLoss(reduction="none")
    parts = []
    try:
        with torch.no_grad():
            for batch in loader:
                batch = module._masked(batch, train=False)
                output = module(batch)
                target = module._at_steps(batch["agent_states"][..., :2], output)
                target_mask = module._at_steps(batch["target_mask"], output)
                posterior = criterion(output, target, target_mask)["posterior"]  # [B, K]
                _, scene, scene_mask = seen["scene"]
                _, map_features, map_mask = seen["map"]
                loc, valid = output["loc"], target_mask.bool()  # [B, K, N, T, 2], [B, N, T]
                last = torch.where(valid, torch.arange(valid.shape[-1]), -1).amax(-1)  # [B, N]
                index = last.clamp(min=0)
                end = loc.gather(3, index[:, None, :, None, None].expand(-1, loc.shape[1], -1, 1, 2)).squeeze(3)  # [B, K, N, 2]
                truth_end = target.gather(2, index[:, :, None, None].expand(-1, -1, 1, 2)).squeeze(2)  # [B, N, 2]
                weight = (last >= 0).float()[:, None]  # [B, 1, N]
                endpoint = ((end - truth_end[:, None]).norm(dim=-1) * weight).sum(-1) / weight.sum(-1).clamp(min=1)  # [B, K]
                masked_target = torch.where(target_mask[:, None, ..., None], target[:, None], loc)
                parts.append({"scene": scene, "scene_mask": scene_mask, "map": map_features, "map_mask": map_mask,
                              "posterior": posterior, "endpoint_best": endpoint.argmin(1),
                              "ade_fde_best": sum(_mode_ade_fde(loc, masked_target, target_mask)).argmin(1),
                              "logits": output.get("prior_logits", output["mode_logits"])})  # the AutoBots prior head
    finally:
        for hook in hooks:
            hook.remove()
    return {key: torch.cat([part[key] for part in parts]) for key in parts[0]}


def summary(logits: torch.Tensor, data: dict[str, torch.Tensor]) -> str:
    probabilities = logits.softmax(-1)  # [B, K]
    endpoint = probabilities.gather(-1, data["endpoint_best"][:, None]).mean()
    posterior = probabilities.gather(-1, data["posterior"].argmax(-1, keepdim=True)).mean()
    return (f"p(endpoint-best mode) {endpoint:.3f}  p(posterior's mode) {posterior:.3f}  "
            f"std across scenes {probabilities.std(0).mean():.4f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a joint task checkpoint (scene-level modes)")
    parser.add_argument("--data", default="data/sumo", help="the data root its train / val caches are in")
    parser.add_argument("--train", type=int, default=3000, help="training scenes (the first of the train split)")
    parser.add_argument("--val", type=int, default=1000, help="validation scenes")
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--target", choices=["posterior", "best"], default="posterior")
    parser.add_argument("--init", choices=["trained", "fresh"], default="trained")
    parser.add_argument("--lr", type=float, default=1e-3)
    args = parser.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    module = load_module(args.checkpoint).eval()
    if module.network.decoder.probability_pool is not None:
        parser.error("the probe covers probability_queries=seeds heads")
    started = time.perf_counter()
    train = collect(module, args.data, "train", args.train)
    val = collect(module, args.data, "val", args.val)
    if train["logits"].ndim != 2:
        parser.error(f"{args.checkpoint}: per-agent modes; the probe is for scene-level (joint) modes")
    print(f"features of {len(train['scene'])} + {len(val['scene'])} scenes in {time.perf_counter() - started:.0f} s")
    agree = (val["posterior"].argmax(-1) == val["endpoint_best"]).float().mean()
    print(f"validation: the posterior's mode is the endpoint-best one in {agree:.1%} of the scenes")
    print(f"checkpoint's head: {summary(val['logits'], val)}")

    head = copy.deepcopy(module.network.decoder)
    parts = (head.probability_attention, head.probability_map, head.probability_feed_forward, head.probability_output)
    if args.init == "fresh":
        for part in parts:
            for layer in part.modules():
                if hasattr(layer, "reset_parameters"):
                    layer.reset_parameters()
    seeds = torch.nn.Parameter(head.probability_seeds.detach().clone())
    optimiser = torch.optim.Adam([seeds, *(p for part in parts for p in part.parameters())], lr=args.lr)

    def logits(data: dict[str, torch.Tensor], rows: torch.Tensor | slice = slice(None)) -> torch.Tensor:
        queries = seeds.expand(len(data["scene"][rows]), -1, -1)
        queries = head.probability_attention(queries, data["scene"][rows], data["scene_mask"][rows])
        queries = head.probability_map(queries, data["map"][rows], data["map_mask"][rows])
        return head.probability_output(head.probability_feed_forward(queries)).squeeze(-1)  # [B, K]

    modes = train["posterior"].shape[-1]
    for epoch in range(args.epochs):
        order = torch.randperm(len(train["scene"]))
        for start in range(0, len(order), 64):
            rows = order[start : start + 64]
            target = train["posterior"][rows] if args.target == "posterior" else F.one_hot(train["ade_fde_best"][rows], modes).float()
            loss = -(target * logits(train, rows).log_softmax(-1)).sum(-1).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
        with torch.no_grad():
            print(f"epoch {epoch} (target {args.target}, init {args.init}): {summary(logits(val), val)}")


if __name__ == "__main__":
    main()
