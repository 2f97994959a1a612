"""AutoBot backbones (Girgis et al., ICLR 2022, "Latent Variable Sequential Set Transformers").

Written from the paper for random-mask pretraining: the input grid covers history *and* future
(T = history_steps + future_steps) with hidden cells zeroed, and the decoder reconstructs all T
steps of every agent, or the steps asked for (``model(batch, steps=...)``, e.g. the future only);
pretraining scores the masked cells, fine-tuning the future cells (the loss target mask decides,
the model does not know the task). Steps hidden in the whole batch are not encoded (they carry
nothing), so a motion-prediction input encodes its history only.

Layout of the parameters (a fine-tuning model takes the first two by prefix):

* ``encoder.``      agents: embedding, then axial blocks of temporal attention (along each track)
                    and social attention (across agents at each step).
* ``map_encoder.``  polylines: per-point MLP, max-pool per polyline, once per scene.
* ``decoder.``      K learned mode seeds decoded for the chosen steps, with temporal attention, cross-
                    attention to the agent's encoded track, social attention across agents (joint)
                    and, in the last block (every block with ``map_in_every_block``), cross-attention
                    to the map; bivariate Gaussian per step; mode probabilities from K learned
                    queries attending to the encoded scene.

Modes are folded into the batch dimension; decoder activations are laid out [B, N, K, T, D] so the
temporal, context and map attentions are plain views and only social attention needs a transpose.
"""

from __future__ import annotations

from typing import Mapping

import torch
import torch.nn.functional as F
from torch import nn

from rmp.models.layers import (
    MLP,
    CrossAttentionLayer,
    FeedForwardLayer,
    SelfAttentionBlock,
    SelfAttentionLayer,
    SinusoidalEncoding,
)
from rmp.masking import anchor_headings, anchor_positions, shown_motion
from rmp.models.steps import check_steps
from rmp.scenario import HEADING, LENGTH, NUM_FEATURES, WIDTH, X, Y, AgentType, PolylineType

# x, y, cos heading, sin heading, displacement per step (dx, dy), displacement known, length, width, shown
AGENT_INPUT_FEATURES = 10
# x, y, direction to the next point (dx, dy), valid flag
MAP_POINT_FEATURES = 5


def _type_index(types: torch.Tensor, num_types: int) -> torch.Tensor:
    """Agent / polyline types with -1 padding -> embedding rows (padding is the last row)."""
    return torch.where((types >= 0) & (types < num_types), types, num_types)


class AgentEncoder(nn.Module):
    """Embeds every shown cell and runs axial (temporal, then social) attention blocks.

    ``forward(input_states [B, N, T, F], displacement [B, N, T, 2], known [B, N, T], shown [B, N, T],
    agent_type [B, N], agent_mask [B, N], steps [T] | None)`` returns the encoded cells [B, N, T, D].
    ``displacement`` / ``known`` come from ``rmp.masking.shown_motion`` (motion between shown cells:
    the source's velocity channel is not read, since it would reveal a hidden neighbour). ``steps``
    are the step indices of the T columns for the time encoding (None: 0 .. T - 1).
    Keys are restricted to shown cells of real agents and a query always sees itself, so a hidden
    cell is a key for itself only: the encoding of every shown cell is independent of the hidden
    ones (which lets ``AutoBot`` drop steps hidden everywhere), and agents with no shown cell stay
    finite.

    Each of the ``num_blocks`` blocks is ``temporal_layers`` temporal layers (the time encoding added
    before each one with ``time_encoding_every_layer``, as AutoBots does; else once at the input)
    followed by one social layer.

    ``agent_frame_inputs``: two more input features, each shown cell's motion turned into its own
    frame (along and across its heading), which reads the same for every agent whatever its direction
    in the scene frame.

    ``hidden_keys``: after the first block, every cell of a real agent is a key, hidden ones too. A
    hidden cell's input says only that it is hidden, so after the first block it holds what the shown
    cells told it (its own track, the other agents at its step): still a function of the shown cells
    only, but what a social layer gathered there (e.g. the ego's shown future at a step where the agent
    itself is hidden, in conditional prediction) now reaches the agent's other cells. Off, such a
    cell's content is dropped.
    """

    def __init__(
        self,
        hidden_dim: int = 128,
        num_blocks: int = 2,
        num_heads: int = 16,
        feedforward_dim: int = 384,
        dropout: float = 0.1,
        num_agent_types: int = len(AgentType),
        max_steps: int = 256,
        position_scale: float = 10.0,
        displacement_scale: float = 1.0,
        size_scale: float = 5.0,
        temporal_layers: int = 2,
        time_encoding_every_layer: bool = True,
        hidden_keys: bool = False,
        agent_frame_inputs: bool = False,
    ):
        super().__init__()
        self.hidden_keys = hidden_keys
        self.agent_frame_inputs = agent_frame_inputs
        self.num_agent_types = num_agent_types
        self.position_scale = position_scale
        self.displacement_scale = displacement_scale
        self.size_scale = size_scale
        self.time_encoding_every_layer = time_encoding_every_layer
        self.input_projection = nn.Linear(AGENT_INPUT_FEATURES + (2 if agent_frame_inputs else 0), hidden_dim)
        self.type_embedding = nn.Embedding(num_agent_types + 1, hidden_dim)
        self.time_encoding = SinusoidalEncoding(hidden_dim, max_steps)
        self.temporal_blocks = nn.ModuleList(
            nn.ModuleList(SelfAttentionBlock(hidden_dim, num_heads, feedforward_dim, dropout) for _ in range(temporal_layers))
            for _ in range(num_blocks)
        )
        self.social_blocks = nn.ModuleList(
            SelfAttentionBlock(hidden_dim, num_heads, feedforward_dim, dropout) for _ in range(num_blocks)
        )

    def features(
        self, input_states: torch.Tensor, displacement: torch.Tensor, known: torch.Tensor, shown: torch.Tensor
    ) -> torch.Tensor:
        """[B, N, T, F] states, [B, N, T, 2] displacements -> [B, N, T, 10] scaled inputs, zero where hidden."""
        flag = shown.to(input_states.dtype)  # [B, N, T]
        heading = input_states[..., HEADING]
        features = torch.stack(
            [
                input_states[..., X] / self.position_scale,
                input_states[..., Y] / self.position_scale,
                torch.cos(heading),
                torch.sin(heading),
                displacement[..., 0] / self.displacement_scale,
                displacement[..., 1] / self.displacement_scale,
                known.to(input_states.dtype),
                input_states[..., LENGTH] / self.size_scale,
                input_states[..., WIDTH] / self.size_scale,
                torch.ones_like(heading),
            ],
            dim=-1,
        )  # [B, N, T, 10]
        if self.agent_frame_inputs:  # the motion in the cell's own frame: along and across its heading
            cos, sin = torch.cos(heading), torch.sin(heading)
            dx, dy = displacement[..., 0] / self.displacement_scale, displacement[..., 1] / self.displacement_scale
            features = torch.cat([features, torch.stack([cos * dx + sin * dy, cos * dy - sin * dx], dim=-1)], dim=-1)  # [B, N, T, 12]
        return features * flag[..., None]

    def forward(
        self,
        input_states: torch.Tensor,
        displacement: torch.Tensor,
        known: torch.Tensor,
        shown: torch.Tensor,
        agent_type: torch.Tensor,
        agent_mask: torch.Tensor,
        steps: torch.Tensor | None = None,
    ) -> torch.Tensor:
        batch, agents, num_steps, _ = input_states.shape
        shown = shown & agent_mask[:, :, None]  # [B, N, T]
        # positions in fp32 even under bf16 autocast (bf16 keeps 3 digits: 0.2 m at 50 m)
        x = _full_precision(self.input_projection, self.features(input_states, displacement, known, shown), self.type_embedding.weight)  # [B, N, T, D]
        x = x + self.type_embedding(_type_index(agent_type, self.num_agent_types))[:, :, None]
        time = self.time_encoding(num_steps if steps is None else steps)  # [T, D]
        if not self.time_encoding_every_layer:
            x = x + time
        dim = x.shape[-1]
        temporal_keys = shown.reshape(batch * agents, num_steps)  # [B * N, T]
        social_keys = shown.transpose(1, 2).reshape(batch * num_steps, agents)  # [B * T, N]
        x = x.reshape(batch * agents, num_steps, dim)  # [B * N, T, D]
        for block, (temporal_layers, social) in enumerate(zip(self.temporal_blocks, self.social_blocks)):
            if self.hidden_keys and block == 1:  # every cell of a real agent informed by now: all are keys
                every = agent_mask[:, :, None].expand(batch, agents, num_steps)  # [B, N, T]
                temporal_keys = every.reshape(batch * agents, num_steps)
                social_keys = every.transpose(1, 2).reshape(batch * num_steps, agents)
            for temporal in temporal_layers:
                if self.time_encoding_every_layer:
                    x = x + time
                x = temporal(x, temporal_keys)  # [B * N, T, D]
            x = x.view(batch, agents, num_steps, dim).transpose(1, 2).reshape(batch * num_steps, agents, dim)  # [B * T, N, D]
            x = social(x, social_keys)  # [B * T, N, D]
            x = x.view(batch, num_steps, agents, dim).transpose(1, 2).reshape(batch * agents, num_steps, dim)  # [B * N, T, D]
        return x.view(batch, agents, num_steps, dim)  # [B, N, T, D]


class MapEncoder(nn.Module):
    """Polylines -> one vector each: per-point MLP, max-pool over valid points, type embedding, FFN.

    ``forward(map_points [B, S, P, 2], map_valid [B, S, P], map_type [B, S])`` returns features
    [B, S, D] and the polyline mask [B, S] (some valid point). Runs once per scene.
    """

    def __init__(
        self,
        hidden_dim: int = 128,
        feedforward_dim: int = 384,
        dropout: float = 0.1,
        num_polyline_types: int = len(PolylineType),
        position_scale: float = 10.0,
    ):
        super().__init__()
        self.num_polyline_types = num_polyline_types
        self.position_scale = position_scale
        self.point_mlp = MLP(MAP_POINT_FEATURES, (hidden_dim,), hidden_dim, norm=True)
        self.type_embedding = nn.Embedding(num_polyline_types + 1, hidden_dim)
        self.norm = nn.LayerNorm(hidden_dim)
        self.feed_forward = FeedForwardLayer(hidden_dim, feedforward_dim, dropout)

    def forward(
        self, map_points: torch.Tensor, map_valid: torch.Tensor, map_type: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        valid = map_valid[..., None].to(map_points.dtype)  # [B, S, P, 1]
        points = map_points / self.position_scale * valid  # [B, S, P, 2]
        step_valid = valid[:, :, 1:] * valid[:, :, :-1]  # [B, S, P - 1, 1]
        direction = F.pad((points[:, :, 1:] - points[:, :, :-1]) * step_valid, (0, 0, 0, 1))  # [B, S, P, 2]
        x = _full_precision(self.point_mlp[0], torch.cat([points, direction, valid], dim=-1), self.type_embedding.weight)  # [B, S, P, D], fp32 positions
        for layer in list(self.point_mlp)[1:]:
            x = layer(x)  # [B, S, P, D]
        x = x.masked_fill(~map_valid[..., None], float("-inf")).amax(dim=2)  # [B, S, D]
        polyline_mask = map_valid.any(dim=-1)  # [B, S]
        x = torch.where(polyline_mask[..., None], x, torch.zeros((), dtype=x.dtype, device=x.device))
        x = self.norm(x + self.type_embedding(_type_index(map_type, self.num_polyline_types)))  # [B, S, D]
        return self.feed_forward(x), polyline_mask


class DecoderBlock(nn.Module):
    """One decoder block on [B, N, K, T, D]: temporal self-attention (``causal``: each step sees the
    earlier ones only, as AutoBots), cross-attention to the agent's encoded track and
    (``map_attention``) to the map, FFN, then (``social``) attention across agents at each step and FFN."""

    def __init__(
        self, hidden_dim: int, num_heads: int, feedforward_dim: int, dropout: float, social: bool, map_attention: bool,
        causal: bool = True,
    ):
        super().__init__()
        self.causal = causal
        self.temporal = SelfAttentionLayer(hidden_dim, num_heads, dropout)
        self.context = CrossAttentionLayer(hidden_dim, num_heads, dropout)
        self.map = CrossAttentionLayer(hidden_dim, num_heads, dropout) if map_attention else None
        self.feed_forward = FeedForwardLayer(hidden_dim, feedforward_dim, dropout)
        self.social = SelfAttentionBlock(hidden_dim, num_heads, feedforward_dim, dropout) if social else None

    def forward(
        self,
        x: torch.Tensor,
        context: torch.Tensor,
        context_mask: torch.Tensor,
        map_features: torch.Tensor,
        map_mask: torch.Tensor,
        agent_mask: torch.Tensor,
        temporal_done: bool = False,
    ) -> torch.Tensor:
        """``x`` [B, N, K, T, D] -> [B, N, K, T, D]; ``temporal_done``: the caller already applied ``self.temporal``."""
        batch, agents, modes, steps, dim = x.shape
        if not temporal_done:
            x = self.temporal(x.reshape(batch * agents * modes, steps, dim), causal=self.causal)  # [B * N * K, T, D]
        x = self.context(x.view(batch * agents, modes * steps, dim), context, context_mask)  # [B * N, K * T, D]
        x = x.view(batch, agents * modes * steps, dim)  # [B, N * K * T, D]
        if self.map is not None:
            x = self.map(x, map_features, map_mask)
        x = self.feed_forward(x).view(batch, agents, modes, steps, dim)
        if self.social is None:
            return x
        y = x.permute(0, 2, 3, 1, 4).reshape(batch * modes * steps, agents, dim)  # [B * K * T, N, D]
        keys = agent_mask[:, None, None, :].expand(batch, modes, steps, agents).reshape(-1, agents)  # [B * K * T, N]
        y = self.social(y, keys)  # [B * K * T, N, D]
        return y.view(batch, modes, steps, agents, dim).permute(0, 3, 1, 2, 4)  # [B, N, K, T, D]


def map_memory(
    map_features: torch.Tensor, map_mask: torch.Tensor, agents: int, per_agent_modes: bool
) -> tuple[torch.Tensor, torch.Tensor]:
    """The map a mode head attends to: [B, S, D] / [B, S] as they are for scene-level modes, repeated
    per decoded agent ([B * N, S, D] / [B * N, S]) when each agent has its own modes."""
    if not per_agent_modes:
        return map_features, map_mask
    return map_features[:, None].expand(-1, agents, -1, -1).flatten(0, 1), map_mask[:, None].expand(-1, agents, -1).flatten(0, 1)


class ModeScorer(nn.Module):
    """A second mode head that scores the K decoded hypotheses (``score_head``).

    AutoBots trains its mode probabilities towards the E-step posterior, and for scene-level modes
    that posterior often favours another mode than the one a scene's agents end nearest to (the one
    joint minFDE, MR and brier-minFDE pick), so the prior learns little more than each mode's
    frequency. This head is trained on that mode instead (``AutoBotLoss``'s ``score`` term) and its
    logits are the model's reported ``mode_logits``; the AutoBots prior stays for the posterior as
    ``prior_logits``. It reads *detached* features, so it cannot change the trajectories: per mode, a
    learned seed plus the mode's decoded features pooled over steps and agents; then attention over
    that mode's per-agent features (scene-level modes), over the scene memory and (optionally) the map.
    """

    def __init__(self, hidden_dim: int, num_heads: int, feedforward_dim: int, dropout: float, num_modes: int, attends_map: bool):
        super().__init__()
        self.seeds = nn.Parameter(torch.randn(num_modes, hidden_dim))  # [K, D]
        self.pool = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, hidden_dim))
        self.agents = CrossAttentionLayer(hidden_dim, num_heads, dropout)
        self.scene = CrossAttentionLayer(hidden_dim, num_heads, dropout)
        self.map = CrossAttentionLayer(hidden_dim, num_heads, dropout) if attends_map else None
        self.feed_forward = FeedForwardLayer(hidden_dim, feedforward_dim, dropout)
        self.output = nn.Linear(hidden_dim, 1)

    def forward(
        self, x: torch.Tensor, agent_mask: torch.Tensor, scene: torch.Tensor, scene_mask: torch.Tensor,
        map_features: torch.Tensor, map_mask: torch.Tensor, per_agent_modes: bool,
    ) -> torch.Tensor:
        """``x`` [B, N, K, T', D] decoder features; ``scene`` [B | B * N, M, D]. Returns logits [B, K] or [B, N, K]."""
        x, scene, map_features = x.detach(), scene.detach(), map_features.detach()
        batch, agents, modes, _, dim = x.shape
        per_mode = x.mean(dim=3)  # [B, N, K, D]
        queries = self.seeds + self.pool(AutoBotDecoder.pooled_modes(x, agent_mask, per_agent_modes))  # [B | B * N, K, D]
        if not per_agent_modes:  # each scene-level mode reads what each of its agents does
            memory = per_mode.permute(0, 2, 1, 3).reshape(batch * modes, agents, dim)  # [B * K, N, D]
            mask = agent_mask[:, None].expand(-1, modes, -1).reshape(batch * modes, agents)  # [B * K, N]
            queries = self.agents(queries.reshape(batch * modes, 1, dim), memory, mask).view(batch, modes, dim)
        queries = self.scene(queries, scene, scene_mask)
        if self.map is not None:
            queries = self.map(queries, *map_memory(map_features, map_mask, agents, per_agent_modes))
        logits = _full_precision(self.output, self.feed_forward(queries)).squeeze(-1)  # [B | B * N, K]
        return logits.view(batch, agents, modes) if per_agent_modes else logits


class AutoBotDecoder(nn.Module):
    """K mode seeds -> per-step bivariate Gaussians for every decoded agent, and K mode logits.

    ``forward`` takes the encoded tracks of the decoded agents ``context`` [B, N', T_c, D] with their
    ``context_mask`` (shown cells) [B, N', T_c], ``agent_type`` / ``agent_mask`` [B, N'], the map
    (``map_features`` [B, S, D], ``map_mask`` [B, S]), the memory the mode queries attend to
    (``scene`` [B, M, D], ``scene_mask`` [B, M]; or one memory per decoded agent, [B * N', M, D],
    with ``per_agent_modes``), the indices of the steps to decode ``steps`` [T'] (int64) and the
    ``anchor`` [B, N', T', 2] of each decoded cell and its distance in steps from the shown cell it
    comes from, ``ahead`` [B, N', T'] (``rmp.masking.anchor_positions``): the network predicts an
    offset from the anchor in units of ``step_scale * (ahead + 1)`` metres (and the spread in the
    same units), and its last layer starts at zero, so an untrained decoder predicts the anchor.
    ``anchor=False``: the head of the published AutoBots, positions in the scene frame directly (in
    units of ``position_scale``; an untrained decoder predicts the origin), with no anchor and no
    growth with the horizon: the model has to find every agent's place from its context.

    Mode probabilities: K learned queries attend to ``scene`` (and the map with
    ``probability_attends_map``); with ``probability_queries="decoder"`` each query also carries its
    mode's decoded features pooled over steps and agents, so the head scores the hypotheses it sees
    (AutoBots: ``"seeds"``, the queries know nothing of the trajectories).

    ``score_head``: the reported ``mode_logits`` come from a ``ModeScorer`` trained on the mode that
    ends nearest the truth, and the AutoBots prior is returned as ``prior_logits`` (for the loss).

    Decoder queries: ``seeds="step_mode"`` learns one seed per (step, mode), as AutoBots does;
    ``"mode_sinusoid"`` adds a learned seed per mode to the sinusoidal encoding of the step.
    Temporal self-attention runs over the decoded steps only (a subset such as the future is its
    own computation, not a slice of decoding every step).
    """

    def __init__(
        self,
        hidden_dim: int = 128,
        num_blocks: int = 2,
        num_heads: int = 16,
        feedforward_dim: int = 384,
        dropout: float = 0.1,
        num_modes: int = 6,
        num_agent_types: int = len(AgentType),
        max_steps: int = 256,
        social: bool = True,
        position_scale: float = 10.0,
        min_scale: float = 0.01,
        max_correlation: float = 0.95,
        map_in_every_block: bool = False,
        seeds: str = "step_mode",
        seed_steps: int = 128,
        causal: bool = True,
        probability_attends_map: bool = True,
        step_scale: float = 0.5,
        probability_queries: str = "seeds",
        score_head: bool = False,
        anchor: bool = True,
        plan_queries: bool = False,
    ):
        super().__init__()
        self.step_scale = step_scale
        self.anchor = anchor
        # the ego's shown cell at each decoded step, relative to the decoded agent's anchor there (the
        # given plan under conditional prediction); the last layer starts at zero: no change untrained
        self.plan_embedding = MLP(3, (hidden_dim,), hidden_dim) if plan_queries else None
        if self.plan_embedding is not None:
            nn.init.zeros_(self.plan_embedding[-1].weight)
            nn.init.zeros_(self.plan_embedding[-1].bias)
        if probability_queries not in ("seeds", "decoder"):
            raise ValueError(f"probability_queries must be 'seeds' or 'decoder', got {probability_queries!r}")
        self.probability_queries = probability_queries
        if seeds not in ("step_mode", "mode_sinusoid"):
            raise ValueError(f"decoder seeds must be 'step_mode' or 'mode_sinusoid', got {seeds!r}")
        self.num_agent_types = num_agent_types
        self.position_scale = position_scale
        self.min_scale = min_scale
        self.max_correlation = max_correlation
        self.seeds = seeds
        if seeds == "step_mode":
            self.step_mode_seeds = nn.Parameter(torch.randn(seed_steps, num_modes, hidden_dim))  # [T_max, K, D]
        else:
            self.mode_seeds = nn.Parameter(torch.randn(num_modes, hidden_dim))  # [K, D]
            self.time_encoding = SinusoidalEncoding(hidden_dim, max_steps)
        self.num_modes = num_modes
        self.type_embedding = nn.Embedding(num_agent_types + 1, hidden_dim)
        # AutoBots attends to the map once, before its last decoder layer; every block is an option
        self.blocks = nn.ModuleList(
            DecoderBlock(
                hidden_dim, num_heads, feedforward_dim, dropout, social, map_in_every_block or index == num_blocks - 1, causal
            )
            for index in range(num_blocks)
        )
        self.output = MLP(hidden_dim, (hidden_dim,), 5)
        nn.init.zeros_(self.output[-1].weight)  # offset 0 from the anchor, unit-ish scales, rho 0
        nn.init.zeros_(self.output[-1].bias)
        self.probability_seeds = nn.Parameter(torch.randn(num_modes, hidden_dim))  # [K, D]
        # "decoder": each mode's query also carries its decoded trajectory (pooled over agents and steps)
        self.probability_pool = (
            nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, hidden_dim)) if probability_queries == "decoder" else None
        )
        self.probability_attention = CrossAttentionLayer(hidden_dim, num_heads, dropout)
        self.probability_map = CrossAttentionLayer(hidden_dim, num_heads, dropout) if probability_attends_map else None
        self.probability_feed_forward = FeedForwardLayer(hidden_dim, feedforward_dim, dropout)
        self.probability_output = nn.Linear(hidden_dim, 1)
        self.scorer = (
            ModeScorer(hidden_dim, num_heads, feedforward_dim, dropout, num_modes, probability_attends_map) if score_head else None
        )

    def queries(self, steps: torch.Tensor) -> torch.Tensor:
        """The decoder's input per (mode, step): [K, T', D]."""
        if self.seeds == "step_mode":
            if not torch.compiler.is_exporting() and int(steps.max()) >= self.step_mode_seeds.shape[0]:
                raise ValueError(f"step {int(steps.max())} is beyond the decoder's seed_steps={self.step_mode_seeds.shape[0]}")
            return self.step_mode_seeds[steps].transpose(0, 1)  # [K, T', D]
        return self.mode_seeds[:, None] + self.time_encoding(steps)[None]  # [K, T', D]

    def forward(
        self,
        context: torch.Tensor,
        context_mask: torch.Tensor,
        agent_type: torch.Tensor,
        agent_mask: torch.Tensor,
        map_features: torch.Tensor,
        map_mask: torch.Tensor,
        scene: torch.Tensor,
        scene_mask: torch.Tensor,
        steps: torch.Tensor,
        anchor: torch.Tensor,
        ahead: torch.Tensor,
        per_agent_modes: bool = False,
        heading: torch.Tensor | None = None,
        plan: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        batch, agents, context_steps, dim = context.shape
        modes = self.num_modes
        queries = self.queries(steps)  # [K, T', D]
        num_steps = queries.shape[1]
        # The decoder input depends only on (agent type, mode, step), so the first block's temporal
        # self-attention is computed once per (type, mode) and gathered: the same numbers for
        # (types + 1) * K sequences instead of B * N * K (every type row, so no data-dependent shape)
        seeds = self.type_embedding.weight[:, None, None] + queries[None]  # [types + 1, K, T', D]
        first = self.blocks[0].temporal(seeds.reshape(-1, num_steps, dim), causal=self.blocks[0].causal).view_as(seeds)
        x = first[_type_index(agent_type, self.num_agent_types)]  # [B, N, K, T', D]
        if self.plan_embedding is not None:
            if plan is None:
                raise ValueError("plan_queries needs the plan features of the decoded steps (AutoBot.plan_features)")
            x = x + self.plan_embedding(plan)[:, :, None]  # [B, N, 1, T', D]: every mode reads the plan
        context = context.reshape(batch * agents, context_steps, dim)  # [B * N, T_c, D]
        context_mask = context_mask.reshape(batch * agents, context_steps)  # [B * N, T_c]
        for index, block in enumerate(self.blocks):
            x = block(x, context, context_mask, map_features, map_mask, agent_mask, temporal_done=index == 0)
        raw = _full_precision(self.output, x).permute(0, 2, 1, 3, 4)  # [B, K, N, T', 5]
        # offsets and spreads grow with the distance in steps from the anchor's shown cell, so a
        # cell next to a shown one starts close to it and far horizons may move further
        if self.anchor:
            reach = (ahead.to(raw.dtype) + 1.0)[:, None, ..., None] * self.step_scale  # [B, 1, N, T', 1], metres
        else:  # the published AutoBots head: positions in the scene frame, in units of position_scale
            reach = raw.new_full((), self.position_scale)
        offset = raw[..., 0:2] * reach  # [B, K, N, T', 2], metres
        scale = F.softplus(raw[..., 2:4]) * reach + self.min_scale  # [B, K, N, T', 2], metres
        rho = torch.tanh(raw[..., 4]) * self.max_correlation  # [B, K, N, T']
        if heading is not None:  # offsets and spreads predicted in each agent's own frame
            offset, scale, rho = rotate_gaussian(offset, scale, rho, heading[:, None].to(raw.dtype), self.max_correlation)
        loc = anchor[:, None] + offset if self.anchor else offset  # [B, K, N, T', 2], metres

        memory = batch * agents if per_agent_modes else batch
        queries = self.probability_seeds.expand(memory, modes, dim)  # [B | B * N, K, D]
        if self.probability_pool is not None:
            queries = queries + self.probability_pool(self.pooled_modes(x, agent_mask, per_agent_modes))
        queries = self.probability_attention(queries, scene, scene_mask)
        if self.probability_map is not None:
            queries = self.probability_map(queries, *map_memory(map_features, map_mask, agents, per_agent_modes))
        mode_logits = _full_precision(self.probability_output, self.probability_feed_forward(queries)).squeeze(-1)  # [B | B * N, K]
        if per_agent_modes:
            mode_logits = mode_logits.view(batch, agents, modes)  # [B, N, K]
        if self.scorer is not None:
            scores = self.scorer(x, agent_mask, scene, scene_mask, map_features, map_mask, per_agent_modes)
            return {"loc": loc, "scale": scale, "rho": rho, "mode_logits": scores, "prior_logits": mode_logits}
        return {"loc": loc, "scale": scale, "rho": rho, "mode_logits": mode_logits}

    @staticmethod
    def pooled_modes(x: torch.Tensor, agent_mask: torch.Tensor, per_agent_modes: bool) -> torch.Tensor:
        """Decoder features [B, N, K, T', D] -> one vector per mode: the mean over steps and (scene-level
        modes) over the real agents, [B, K, D]; per agent, [B * N, K, D]."""
        per_mode = x.mean(dim=3)  # [B, N, K, D]
        if per_agent_modes:
            return per_mode.flatten(0, 1)  # [B * N, K, D]
        weight = agent_mask.to(per_mode.dtype)[:, :, None, None]  # [B, N, 1, 1]
        return (per_mode * weight).sum(1) / weight.sum(1).clamp(min=1)  # [B, K, D]


class AutoBot(nn.Module):
    """AutoBot-Joint (``joint=True``: all agents, scene-level modes) or AutoBot-Ego (the focal agent, row 0).

    ``forward(batch)`` reads ``input_states`` [B, N, T, F] (FEATURES order, zero where hidden),
    ``shown`` [B, N, T] bool, ``agent_mask`` [B, N], ``agent_type`` [B, N] (-1 padding),
    ``map_points`` [B, S, P, 2], ``map_valid`` [B, S, P], ``map_type`` [B, S] and returns, for
    N' decoded agents and the T' decoded steps, in scene-frame metres (the common output contract):

    * ``loc``   [B, K, N', T', 2]  Gaussian means (anchor + learned offset)
    * ``scale`` [B, K, N', T', 2]  standard deviations (> 0)
    * ``rho``   [B, K, N', T']     correlations in (-max_correlation, max_correlation)
    * ``mode_logits`` [B, K]       unnormalised mode log-probabilities (scene-level for joint), or
                                   [B, N', K] when each agent has its own modes
    * ``prior_logits``             (``score_head`` only) the AutoBots prior, same shape; the
                                   reported ``mode_logits`` are then the ``ModeScorer``'s
    * ``steps`` [T'] int64         the decoded step indices

    ``forward(batch, steps, agents)``: ``steps`` [T'] are the step indices to decode (e.g. the future
    steps for motion prediction); None decodes all T. ``agents="all"`` decodes every row (pretraining
    reconstructs every agent); AutoBot-Ego then decodes each row as its own ego, with per-agent modes
    (the real rows only, packed, when some are padding: ``_decode_real_rows``).
    AutoBot-Ego also takes ``agents`` = a [B, R] int64 tensor of rows: those rows only, each as its own
    ego (N' = R; pretraining with ``pretrain.decode_rows``), with the outputs of decoding every row.
    ``agents=None``: the backbone's own set (joint: every row; ego: the focal row 0, N' = 1).

    Only shown cells reach the network: positions, headings and sizes of shown cells, the motion
    between shown cells (``rmp.masking.shown_motion``) and the anchors of the predictions
    (``rmp.masking.anchor_positions``), so the outputs are a function of the shown cells.

    With ``drop_hidden_steps`` (the default) the steps hidden in every cell of the batch are
    removed before the encoder: no attention ever uses a hidden cell as a key (except for itself),
    so they carry nothing, and the outputs are those of encoding every step, to float rounding.
    For motion prediction this encodes the history only, like the official AutoBots.

    ``agent_frame_outputs`` (off by default): each decoded cell's offset from its anchor, and its
    spread, are predicted in the frame of the shown cell the anchor comes from (x along that cell's
    heading; ``rmp.masking.anchor_headings``) and turned into the scene frame (``rotate_gaussian``),
    so "keep going, slow down, turn left" reads the same for every agent whatever its direction in
    the scene frame; without it the offsets are scene-frame, which suits the focal agent (the frame
    is its own) and no other.

    ``anchor`` (on by default): the decoder predicts offsets from each cell's anchor (constant velocity
    from the shown cells); ``anchor=False`` is the published AutoBots head, scene-frame positions
    directly (``AutoBotDecoder``), the setting in which the RMP paper measured occlusion handling.

    ``plan_queries`` (off by default): a direct route from the ego's plan to the others: the decoder
    query of every agent at step t also carries the ego's shown cell at t, relative to that agent's
    anchor (``plan_features``), so under conditional prediction an agent at step t reads the ego's
    given position at t, not only through the ego's encoded history. Zero where the ego's cell is
    hidden (under motion prediction: a constant input); its last layer starts at zero, so an
    untrained model with the option predicts what it does without.

    ``score_head`` (off by default; ``ModeScorer``): mode probabilities from a head trained on the
    mode that ends nearest the truth, on detached features.

    ``hidden_keys`` (off by default; ``AgentEncoder``): after the first encoder block the hidden cells
    of real agents are keys too, and the decoder reads them as context; still a function of the
    shown cells only (``tests/test_leakage.py``). Steps hidden everywhere are dropped all the same.
    """

    encoder_prefixes: tuple[str, ...] = ("encoder.", "map_encoder.")

    def __init__(
        self,
        joint: bool = True,
        hidden_dim: int = 128,
        num_encoder_blocks: int = 2,
        num_decoder_blocks: int = 2,
        num_heads: int = 16,
        feedforward_dim: int = 384,
        dropout: float = 0.1,
        num_modes: int = 6,
        num_agent_types: int = len(AgentType),
        num_polyline_types: int = len(PolylineType),
        max_steps: int = 256,
        position_scale: float = 10.0,
        displacement_scale: float = 1.0,
        size_scale: float = 5.0,
        min_scale: float = 0.01,
        max_correlation: float = 0.95,
        map_in_every_block: bool = False,
        drop_hidden_steps: bool = True,
        temporal_layers: int = 2,
        time_encoding_every_layer: bool = True,
        decoder_seeds: str = "step_mode",
        seed_steps: int = 128,
        causal_decoder: bool = True,
        probability_attends_map: bool = True,
        step_scale: float = 0.5,
        probability_queries: str = "seeds",
        hidden_keys: bool = False,
        agent_frame_outputs: bool = False,
        agent_frame_inputs: bool = False,
        score_head: bool = False,
        anchor: bool = True,
        plan_queries: bool = False,
    ):
        super().__init__()
        self.plan_queries = plan_queries
        self.position_scale = position_scale
        if agent_frame_outputs and not anchor:
            raise ValueError("agent_frame_outputs turns offsets from an anchor into the scene frame; it needs anchor=True")
        self.joint = joint
        self.hidden_keys = hidden_keys
        self.agent_frame_outputs = agent_frame_outputs
        self.drop_hidden_steps = drop_hidden_steps
        self.num_modes = num_modes
        self.encoder = AgentEncoder(
            hidden_dim, num_encoder_blocks, num_heads, feedforward_dim, dropout, num_agent_types, max_steps,
            position_scale, displacement_scale, size_scale, temporal_layers, time_encoding_every_layer, hidden_keys,
            agent_frame_inputs,
        )  # fmt: skip
        self.map_encoder = MapEncoder(hidden_dim, feedforward_dim, dropout, num_polyline_types, position_scale)
        self.decoder = AutoBotDecoder(
            hidden_dim, num_decoder_blocks, num_heads, feedforward_dim, dropout, num_modes, num_agent_types,
            max_steps, joint, position_scale, min_scale, max_correlation, map_in_every_block, decoder_seeds,
            seed_steps, causal_decoder, probability_attends_map, step_scale, probability_queries, score_head, anchor,
            plan_queries,
        )  # fmt: skip

    def forward(
        self,
        batch: Mapping[str, torch.Tensor],
        steps: torch.Tensor | None = None,
        agents: str | None = None,
        encoded: torch.Tensor | None = None,
    ) -> dict[str, torch.Tensor]:
        """``encoded`` [T_c]: the steps to encode when the caller knows every other step is hidden in
        every cell (an exported motion predictor: the history); None finds them (``encoded_steps``)."""
        rows = None
        if isinstance(agents, torch.Tensor):  # [B, R] row indices, each decoded as its own ego
            if self.joint:
                raise ValueError("AutoBot-Joint decodes every agent with scene-level modes; a row subset is for AutoBot-Ego")
            rows, agents = agents, "all"
        if agents not in (None, "all"):
            raise ValueError(f"agents must be None (the backbone's own set), 'all' or a [B, R] tensor of rows, got {agents!r}")
        input_states, shown, agent_mask, agent_type = _check_inputs(batch)
        num_steps = input_states.shape[2]
        steps = check_steps(steps, num_steps, input_states.device)  # [T']
        shown = shown & agent_mask[:, :, None]  # [B, N, T]
        positions = input_states[..., [X, Y]]
        displacement, known = shown_motion(positions, shown)  # [B, N, T, 2], [B, N, T]
        anchor, _, ahead = anchor_positions(positions, shown, steps, displacement)  # [B, N, T', 2], [B, N], [B, N, T']
        # agent_frame_outputs: each decoded cell's offset in the frame of its anchor's shown cell
        heading = anchor_headings(input_states[..., HEADING], shown, steps) if self.agent_frame_outputs else None  # [B, N, T']
        plan = self.plan_features(batch, positions, shown, steps, anchor) if self.plan_queries else None  # [B, N, T', 3]
        if encoded is None:
            encoded = self.encoded_steps(shown)  # [T_c] or None (all)
        if encoded is not None:
            input_states, shown = input_states[:, :, encoded], shown[:, :, encoded]  # [B, N, T_c, ...]
            displacement, known = displacement[:, :, encoded], known[:, :, encoded]
        context = self.encoder(input_states, displacement, known, shown, agent_type, agent_mask, encoded)  # [B, N, T_c, D]
        if self.hidden_keys:  # the decoder reads the hidden cells too (they hold what the shown ones told them)
            shown = agent_mask[:, :, None].expand_as(shown)  # [B, N, T_c]
        map_features, map_mask = self.map_encoder(batch["map_points"], batch["map_valid"], batch["map_type"])
        batch_size, num_agents, context_steps, dim = context.shape
        per_agent = False
        if self.joint:
            decoded = slice(None)
            scene, scene_mask = context.reshape(batch_size, -1, dim), shown.reshape(batch_size, -1)  # [B, N * T, D]
        elif rows is not None:  # the chosen rows, each decoded as its own ego
            per_agent = True
            context, shown, agent_type, agent_mask, anchor, ahead = (
                gather_rows(value, rows) for value in (context, shown, agent_type, agent_mask, anchor, ahead)
            )  # [B, R, ...]
            heading = None if heading is None else gather_rows(heading, rows)
            plan = None if plan is None else gather_rows(plan, rows)
            decoded = slice(None)
            scene, scene_mask = context.reshape(-1, context_steps, dim), shown.reshape(-1, context_steps)  # [B * R, T_c, D]
        elif agents == "all" and bool(agent_mask.any()) and not bool(agent_mask.all()):  # every real row as its own ego; padding rows not decoded
            output = self._decode_real_rows(
                context, shown, agent_type, agent_mask, map_features, map_mask, steps, anchor, ahead, heading, plan
            )  # fmt: skip
            output["steps"] = steps
            return output
        elif agents == "all":  # every row decoded as its own ego, each with its own modes
            decoded, per_agent = slice(None), True
            scene, scene_mask = context.reshape(-1, context_steps, dim), shown.reshape(-1, context_steps)  # [B * N, T_c, D]
        else:  # the focal agent is row 0 (see rmp.data.loader)
            decoded = slice(0, 1)
            scene, scene_mask = context[:, 0], shown[:, 0]  # [B, T_c, D]
        output = self.decoder(
            context[:, decoded], shown[:, decoded], agent_type[:, decoded], agent_mask[:, decoded],
            map_features, map_mask, scene, scene_mask, steps, anchor[:, decoded], ahead[:, decoded], per_agent,
            None if heading is None else heading[:, decoded], None if plan is None else plan[:, decoded],
        )  # fmt: skip
        output["steps"] = steps
        return output

    def _decode_real_rows(
        self, context: torch.Tensor, shown: torch.Tensor, agent_type: torch.Tensor, agent_mask: torch.Tensor,
        map_features: torch.Tensor, map_mask: torch.Tensor, steps: torch.Tensor, anchor: torch.Tensor, ahead: torch.Tensor,
        heading: torch.Tensor | None, plan: torch.Tensor | None,
    ) -> dict[str, torch.Tensor]:
        """AutoBot-Ego's every-row decoding (``agents="all"``) of the real rows only, packed: each real
        row [B, N] -> one of M scenes of one agent (its scene's map beside it), so padding rows cost
        nothing; the outputs are those of decoding every row (an ego row reads only its own track,
        its own map and no other row), scattered back to [B, ..., N, ...]. Padding rows get loc 0,
        scale 1, rho 0 and logits 0: finite, and read by nobody (they have no cell to score)."""
        scene_of, row_of = agent_mask.nonzero(as_tuple=True)  # [M]

        def pack(value: torch.Tensor) -> torch.Tensor:  # [B, N, ...] -> [M, 1, ...]
            return value[scene_of, row_of][:, None]

        packed = self.decoder(
            pack(context), pack(shown), pack(agent_type), pack(agent_mask), map_features[scene_of], map_mask[scene_of],
            context[scene_of, row_of], shown[scene_of, row_of], steps, pack(anchor), pack(ahead), True,
            None if heading is None else pack(heading), None if plan is None else pack(plan),
        )  # fmt: skip
        batch, agents = agent_mask.shape
        output = {}
        for key, value in packed.items():
            # the agent axis: 2 of loc / scale / rho [M, K, 1, T', ...], 1 of the per-agent logits [M, 1, K]
            axis = 1 if key in ("mode_logits", "prior_logits") else 2
            moved = value.movedim(axis, 1)[:, 0]  # [M, ...] without the agent axis
            fill = 1.0 if key == "scale" else 0.0
            full = moved.new_full((batch, agents, *moved.shape[1:]), fill)
            full = full.index_put((scene_of, row_of), moved)  # [B, N, ...]
            output[key] = full.movedim(1, axis)  # the agent axis back where it was: [B, K, N, ...] or [B, N, K]
        return output

    def plan_features(self, batch: Mapping[str, torch.Tensor], positions: torch.Tensor, shown: torch.Tensor, steps: torch.Tensor,
                      anchor: torch.Tensor) -> torch.Tensor:
        """[B, N, T', 3] for ``plan_queries``: at each decoded step, the ego's shown position there
        relative to each agent's anchor (in units of ``position_scale``) and whether it is shown; zero
        where the ego's cell is hidden (every future cell under motion prediction, none of its future
        under conditional prediction). A function of the shown cells only."""
        if "ego_index" not in batch:
            raise KeyError("plan_queries needs batch['ego_index'] (the ego's row)")
        rows = torch.arange(positions.shape[0], device=positions.device)
        ego = batch["ego_index"].to(positions.device)
        ego_at = positions[rows, ego][:, steps]  # [B, T', 2]
        ego_shown = shown[rows, ego][:, steps].to(positions.dtype)  # [B, T']
        relative = (ego_at[:, None] - anchor) / self.position_scale * ego_shown[:, None, :, None]  # [B, N, T', 2]
        return torch.cat([relative, ego_shown[:, None, :, None].expand(*relative.shape[:-1], 1)], dim=-1)

    def encoded_steps(self, shown: torch.Tensor) -> torch.Tensor | None:
        """The steps the encoder runs on, [T_c] int64, given ``shown`` [B, N, T] (already ``& agent_mask``).

        None (every step) unless ``drop_hidden_steps``; else the steps with a shown cell somewhere in
        the batch, or step 0 alone when nothing is shown (the encoder needs one column; it is hidden,
        so only the null keys answer, as before).
        """
        if not self.drop_hidden_steps:
            return None
        any_shown = shown.flatten(0, 1).any(dim=0)  # [T]
        if bool(any_shown.all()):
            return None
        encoded = any_shown.nonzero().squeeze(1)  # [T_c]
        return encoded if encoded.numel() else encoded.new_zeros(1)


class AutoBotJoint(AutoBot):
    """AutoBot-Joint: decodes every agent with scene-level modes."""

    fixed_options = ("joint",)
    joint = True  # scene-level modes (the instance attribute says the same)

    def __init__(self, **config):
        super().__init__(joint=True, **config)


class AutoBotEgo(AutoBot):
    """AutoBot-Ego: decodes the focal agent (row 0) only; social attention in the encoder only."""

    fixed_options = ("joint",)
    joint = False

    def __init__(self, **config):
        super().__init__(joint=False, **config)


def rotate_gaussian(
    offset: torch.Tensor, scale: torch.Tensor, rho: torch.Tensor, angle: torch.Tensor, max_correlation: float = 0.95
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A bivariate Gaussian given in a frame turned by ``angle`` (radians) -> the same Gaussian in the
    outer frame: mean ``offset`` [..., 2] rotated, covariance R S R^T (S from ``scale`` [..., 2] and
    ``rho`` [...]), returned as standard deviations and a correlation capped at ``max_correlation``
    (the loss divides by 1 - rho^2; a narrow spread turned by 45 degrees would reach |rho| near 1)."""
    cos, sin = torch.cos(angle), torch.sin(angle)
    x, y = offset[..., 0], offset[..., 1]
    rotated = torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)
    a, d = scale[..., 0] ** 2, scale[..., 1] ** 2
    b = rho * scale[..., 0] * scale[..., 1]
    a2 = cos * cos * a - 2 * cos * sin * b + sin * sin * d
    d2 = sin * sin * a + 2 * cos * sin * b + cos * cos * d
    b2 = cos * sin * (a - d) + (cos * cos - sin * sin) * b
    sx, sy = a2.sqrt(), d2.sqrt()
    return rotated, torch.stack([sx, sy], dim=-1), (b2 / (sx * sy)).clamp(-max_correlation, max_correlation)


def gather_rows(values: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
    """``values`` [B, N, ...] at the agent rows ``rows`` [B, R] (int64) -> [B, R, ...]."""
    index = rows.reshape(*rows.shape, *([1] * (values.ndim - 2))).expand(-1, -1, *values.shape[2:])
    return values.gather(1, index)


def _full_precision(head: nn.Module, x: torch.Tensor, body: torch.Tensor | None = None) -> torch.Tensor:
    """``head(x)`` in fp32 even under bf16 autocast: used for the layers that read positions (the
    input projections) and write them (the output heads); they are tiny, and a bf16 offset of 15 m
    would carry about 6 cm of rounding into every predicted position and the loss. ``body``: a
    parameter of the layers that read the result, whose dtype it takes (a network whose body was cast
    by ``body_to``; a no-op otherwise)."""
    with torch.autocast(x.device.type, enabled=False):
        out = head(x.float())
    return out if body is None else out.to(body.dtype)


def full_precision_heads(network: nn.Module) -> list[nn.Module]:
    """The layers of an AutoBot that ``_full_precision`` runs in fp32."""
    heads: list[nn.Module] = []
    for module in network.modules():
        if isinstance(module, AgentEncoder):
            heads.append(module.input_projection)
        elif isinstance(module, MapEncoder):
            heads.append(module.point_mlp[0])
        elif isinstance(module, AutoBotDecoder):
            heads += [module.output, module.probability_output]
        elif isinstance(module, ModeScorer):
            heads.append(module.output)
    return heads


def body_to(network: nn.Module, dtype: torch.dtype) -> nn.Module:
    """Cast an AutoBot's body to ``dtype`` (e.g. bf16 for inference on the CPU's matrix units),
    keeping the layers that read and write positions in fp32: inputs and outputs stay fp32, in metres.
    In place; returns ``network``."""
    heads = full_precision_heads(network)
    network.to(dtype)
    for head in heads:
        head.float()
    return network


def _check_inputs(batch: Mapping[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The agent tensors of a batch, with a clear error when one is missing or misshapen."""
    missing = [key for key in ("input_states", "shown", "agent_mask", "agent_type", "map_points", "map_valid", "map_type") if key not in batch]
    if missing:
        raise KeyError(f"AutoBot needs batch keys {missing} (input_states / shown come from rmp.masking)")
    input_states, shown = batch["input_states"], batch["shown"]
    agent_mask, agent_type = batch["agent_mask"], batch["agent_type"]
    if input_states.ndim != 4 or input_states.shape[-1] != NUM_FEATURES:
        raise ValueError(f"input_states has shape {tuple(input_states.shape)}, expected [B, N, T, {NUM_FEATURES}]")
    if shown.shape != input_states.shape[:3]:
        raise ValueError(f"shown has shape {tuple(shown.shape)}, expected {tuple(input_states.shape[:3])}")
    if agent_mask.shape != input_states.shape[:2] or agent_type.shape != input_states.shape[:2]:
        raise ValueError(
            f"agent_mask {tuple(agent_mask.shape)} / agent_type {tuple(agent_type.shape)} do not match [B, N] = {tuple(input_states.shape[:2])}"
        )
    return input_states, shown.bool(), agent_mask.bool(), agent_type
