"""HiVT backbone (Zhou et al., CVPR 2022, "HiVT: Hierarchical Vector Transformer for Multi-Agent
Motion Prediction"), written from the paper for random-mask pretraining, in pure PyTorch.

Every agent is encoded in its own frame, so the whole network is invariant to translating and
rotating the scene; the predictions are moved back to the scene frame at the very end.

Leak-free by construction: the network reads ``input_states`` only where ``shown`` is True, and the
frames, neighbour sets and map neighbourhoods come from shown cells only, so hidden cells (whatever
they hold) change nothing, and an agent with no shown cell influences nobody.

* **Agent frames** (``agent_frames``). An agent's *anchor* is its last shown cell at or before step
  ``history_steps - 1`` (else its first shown cell after it); the frame's origin is the anchor's
  position and its +x axis the anchor's heading.
* ``local_encoder.``      per agent, in its own frame:
  - ``agent_agent``   at every step, attention of the agent's cell over the neighbours shown at that
                      step within ``local_radius`` (distance between the two positions at that step);
                      a cell is its motion (``rmp.masking.shown_motion``: the displacement per step
                      from the previous shown cell, else zero and a flag; never the stored velocity,
                      which would reveal a hidden predecessor), heading and size, in the agent's frame;
  - ``temporal``      a transformer over the agent's steps with a class token; only shown steps are
                      keys, so the same encoder reads a history (motion prediction) or a random
                      subset of history and future (pretraining);
  - ``agent_lane``    attention over the map segments whose middle lies within ``local_radius`` of
                      the anchor, rotated and translated into the agent's frame.
* ``global_interactor.``  attention over all agents with an anchor, with the relative pose (position and
  heading of the other anchor in the receiver's frame) as edge feature; projected to K mode embeddings.
* ``decoder.``            per agent and mode, a Laplace location and scale for each decoded step and a
  mode logit. ``loc`` = anchor + offset, offset rotated back to the scene frame; the last layer of the
  offset starts at zero, so an untrained model predicts the anchor everywhere.

The local encoder and the global interactor are the pretrained encoder (``encoder_prefixes``); the
decoder reconstructs all T steps in pretraining (``steps=None``) or the steps asked for.

Relations are edge lists (``rmp.models.layers.edge_attention``) built from the dense masks, so the
cost grows with the pairs that exist (shown neighbours, nearby segments), not with the padded grid.
"""

from __future__ import annotations

import dataclasses
import math
from functools import partial
from typing import Mapping, Sequence

import torch
import torch.nn.functional as F
from torch import nn

from rmp.models.layers.attention import attend
from rmp.models.layers.dropout import Dropout
from rmp.models.layers.edge_attention import EdgeAttentionBlock
from rmp.masking import anchor_positions, shown_motion
from rmp.models.steps import check_steps
from rmp.scenario import HEADING, LENGTH, NUM_FEATURES, WIDTH, X, Y, AgentType, PolylineType

# displacement per step (2), its flag, cos / sin heading, length, width
MOTION_FEATURES = 7


def _type_index(types: torch.Tensor, num_types: int) -> torch.Tensor:
    """Types with -1 padding -> embedding rows (unknown and padding share the last row)."""
    return torch.where((types >= 0) & (types < num_types), types, num_types)


def to_frame(vector: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Scene-frame vectors [..., 2] into frames at angle theta (``cos``, ``sin`` [...]): R(-theta) v."""
    x, y = vector[..., 0], vector[..., 1]
    return torch.stack([cos * x + sin * y, cos * y - sin * x], dim=-1)


def from_frame(vector: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Frame vectors [..., 2] back to the scene frame: R(theta) v."""
    x, y = vector[..., 0], vector[..., 1]
    return torch.stack([cos * x - sin * y, sin * x + cos * y], dim=-1)


@dataclasses.dataclass
class AgentFrames:
    """Each agent's local frame, from its anchor cell: ``origin`` [B, N, 2] (scene metres), ``heading``,
    ``cos``, ``sin`` [B, N] (radians from the scene's +x) and ``valid`` [B, N] (the agent has a shown
    cell; the others get the scene frame, origin 0 and heading 0)."""

    origin: torch.Tensor
    heading: torch.Tensor
    cos: torch.Tensor
    sin: torch.Tensor
    valid: torch.Tensor


def agent_frames(input_states: torch.Tensor, shown: torch.Tensor, history_steps: torch.Tensor) -> AgentFrames:
    """The frame of every agent from its anchor: the last shown cell at or before ``history_steps - 1``,
    else the first shown cell after it.

    ``input_states`` [B, N, T, F], ``shown`` [B, N, T] bool, ``history_steps`` [B] int64.
    """
    num_steps = shown.shape[-1]
    step = torch.arange(num_steps, device=shown.device)  # [T]
    observed = step <= (history_steps.to(shown.device).reshape(-1, 1, 1) - 1)  # [B, 1, T]
    last_observed = torch.where(shown & observed, step, -1).amax(dim=-1)  # [B, N], -1: none
    first_shown = torch.where(shown, step, num_steps).amin(dim=-1)  # [B, N], T: none
    anchor = torch.where(last_observed >= 0, last_observed, first_shown).clamp(max=num_steps - 1)  # [B, N]
    valid = shown.any(dim=-1)  # [B, N]
    cell = input_states.gather(2, anchor[:, :, None, None].expand(-1, -1, 1, input_states.shape[-1])).squeeze(2)  # [B, N, F]
    zero = cell.new_zeros(())
    origin = torch.where(valid[..., None], cell[..., X : Y + 1], zero)  # [B, N, 2]
    heading = torch.where(valid, cell[..., HEADING], zero)  # [B, N]
    return AgentFrames(origin, heading, torch.cos(heading), torch.sin(heading), valid)


def motion_features(
    displacement: torch.Tensor, known: torch.Tensor, states: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor, size_scale: float
) -> torch.Tensor:
    """One cell as seen from a frame at angle theta: [..., 7] = displacement (metres per step) and its
    flag, cos / sin of the heading relative to theta, size / ``size_scale``.

    ``displacement`` [..., 2], ``known`` [...] bool (``shown_motion``), ``states`` [..., F],
    ``cos`` / ``sin`` [...].
    """
    heading = states[..., HEADING]
    cos_heading, sin_heading = torch.cos(heading), torch.sin(heading)
    return torch.cat(
        [
            to_frame(displacement, cos, sin),
            known[..., None].to(states.dtype),
            torch.stack([cos_heading * cos + sin_heading * sin, sin_heading * cos - cos_heading * sin], dim=-1),
            states[..., LENGTH : WIDTH + 1] / size_scale,
        ],
        dim=-1,
    )  # [..., 9]


class MultiInputEmbedding(nn.Module):
    """Several continuous inputs (and an optional category) -> one embedding.

    Each input goes through ``Linear -> LayerNorm -> ReLU -> Linear``; the branches and the category
    embedding are summed, then ``LayerNorm -> ReLU -> Linear -> LayerNorm``.
    ``forward([x_1 [..., d_1], ...], category [...] | None) -> [..., D]``.
    """

    def __init__(self, in_dims: Sequence[int], dim: int, num_categories: int = 0):
        super().__init__()
        self.branches = nn.ModuleList(
            nn.Sequential(nn.Linear(in_dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, dim))
            for in_dim in in_dims
        )
        self.category = nn.Embedding(num_categories, dim) if num_categories else None
        self.output = nn.Sequential(nn.LayerNorm(dim), nn.ReLU(inplace=True), nn.Linear(dim, dim), nn.LayerNorm(dim))

    def forward(self, inputs: Sequence[torch.Tensor], category: torch.Tensor | None = None) -> torch.Tensor:
        if len(inputs) != len(self.branches):
            raise ValueError(f"expected {len(self.branches)} inputs, got {len(inputs)}")
        x = sum(branch(value) for branch, value in zip(self.branches, inputs))
        if category is not None:
            if self.category is None:
                raise ValueError("this embedding was built without categories")
            x = x + self.category(category)
        return self.output(x)


class AgentAgentEncoder(nn.Module):
    """Per step, each shown cell attends to the neighbours shown at that step within ``radius`` metres.

    ``forward(input_states [B, N, T, F], shown [B, N, T], agent_type [B, N], frames)`` returns the
    embeddings of the shown cells [M, D], in the order of ``shown.nonzero()``. Cells and neighbours
    are described in the frame of the receiving agent.
    """

    def __init__(
        self, dim: int, num_heads: int, dropout: float, radius: float, num_agent_types: int, position_scale: float, size_scale: float
    ):
        super().__init__()
        self.radius = radius
        self.num_agent_types = num_agent_types
        self.position_scale = position_scale
        self.size_scale = size_scale
        self.cell_embedding = MultiInputEmbedding([MOTION_FEATURES], dim, num_agent_types + 1)
        self.neighbour_embedding = MultiInputEmbedding([MOTION_FEATURES, 2], dim, num_agent_types + 1)
        self.block = EdgeAttentionBlock(dim, num_heads, dropout)

    def forward(self, input_states: torch.Tensor, shown: torch.Tensor, agent_type: torch.Tensor, frames: AgentFrames) -> torch.Tensor:
        batch, agents, steps, _ = input_states.shape
        position = input_states[..., X : Y + 1]  # [B, N, T, 2]
        displacement, known = shown_motion(position, shown)  # [B, N, T, 2] metres per step, [B, N, T]

        flat_states = input_states.reshape(-1, input_states.shape[-1])  # [B * N * T, F]
        flat_displacement, flat_known = displacement.reshape(-1, 2), known.reshape(-1)
        types = _type_index(agent_type, self.num_agent_types).reshape(-1)  # [B * N]
        frame_cos, frame_sin = frames.cos.reshape(-1), frames.sin.reshape(-1)  # [B * N]

        cells = shown.reshape(-1).nonzero().squeeze(1)  # [M], flat (agent, step) index
        cell_agent = cells // steps  # [M]
        features = motion_features(
            flat_displacement[cells], flat_known[cells], flat_states[cells], frame_cos[cell_agent], frame_sin[cell_agent], self.size_scale
        )
        x = self.cell_embedding([features], types[cell_agent])  # [M, D]

        shown_by_step = shown.transpose(1, 2)  # [B, T, N]
        position_by_step = position.transpose(1, 2)  # [B, T, N, 2]
        distance = torch.linalg.vector_norm(position_by_step[:, :, :, None] - position_by_step[:, :, None], dim=-1)  # [B, T, N, N]
        others = ~torch.eye(agents, dtype=torch.bool, device=shown.device)
        pairs = shown_by_step[..., :, None] & shown_by_step[..., None, :] & others & (distance < self.radius)  # [B, T, i, j]
        b, t, i, j = pairs.nonzero(as_tuple=True)  # [E] each: receiver i, neighbour j at step t
        receiver_agent, neighbour_agent = b * agents + i, b * agents + j  # [E]
        receiver_cell, neighbour_cell = receiver_agent * steps + t, neighbour_agent * steps + t  # [E]
        slot = torch.full((batch * agents * steps,), -1, dtype=torch.long, device=shown.device)
        slot[cells] = torch.arange(cells.numel(), device=shown.device)
        cos, sin = frame_cos[receiver_agent], frame_sin[receiver_agent]  # [E], the receiver's frame
        neighbour = motion_features(
            flat_displacement[neighbour_cell], flat_known[neighbour_cell], flat_states[neighbour_cell], cos, sin, self.size_scale
        )  # [E, 7]
        offset = flat_states[neighbour_cell, X : Y + 1] - flat_states[receiver_cell, X : Y + 1]  # [E, 2]
        relative = to_frame(offset, cos, sin) / self.position_scale  # [E, 2]
        memory = self.neighbour_embedding([neighbour, relative], types[neighbour_agent])  # [E, D]
        return self.block(x, slot[receiver_cell], memory=memory)  # [M, D]


class TemporalLayer(nn.Module):
    """Pre-norm transformer layer: self-attention restricted to the allowed keys, then a 4x FFN."""

    def __init__(self, dim: int, num_heads: int, dropout: float):
        super().__init__()
        self.num_heads = num_heads
        self.norm1 = nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.norm2 = nn.LayerNorm(dim)
        self.feed_forward = nn.Sequential(
            nn.Linear(dim, 4 * dim), nn.ReLU(inplace=True), Dropout(dropout), nn.Linear(4 * dim, dim)
        )
        self.dropout = Dropout(dropout)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """``x`` [S, L, D], ``key_mask`` [S, L] bool (True: may be attended; every row needs one)."""
        q, k, v = self.qkv(self.norm1(x)).chunk(3, dim=-1)  # 3 x [S, L, D]
        x = x + self.dropout(self.out(attend(q, k, v, self.num_heads, key_mask[:, None, :])))
        return x + self.dropout(self.feed_forward(self.norm2(x)))  # [S, L, D]


class TemporalEncoder(nn.Module):
    """A transformer over each agent's steps with a learned class token; only shown steps are keys.

    ``forward(cells [M, D] (the shown cells in ``shown.nonzero()`` order), shown [B, N, T])`` returns
    the class token of every agent [B, N, D]. Steps shown nowhere in the batch are dropped first (they
    are nobody's key), and each step keeps the learned embedding of its real index.
    """

    def __init__(self, dim: int, num_heads: int, dropout: float, num_layers: int, max_steps: int):
        super().__init__()
        self.class_token = nn.Parameter(torch.zeros(dim))
        self.step_embedding = nn.Parameter(torch.zeros(max_steps, dim))  # [T_max, D]
        self.layers = nn.ModuleList(TemporalLayer(dim, num_heads, dropout) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, cells: torch.Tensor, shown: torch.Tensor) -> torch.Tensor:
        batch, agents, _ = shown.shape
        dim = cells.shape[-1]
        kept = shown.flatten(0, 1).any(dim=0).nonzero().squeeze(1)  # [T_c]
        if kept.numel() == 0:  # nothing shown: the class tokens alone
            kept = kept.new_zeros(1)
        shown = shown[:, :, kept]  # [B, N, T_c]
        steps = kept.numel()
        # hidden cells hold zeros: they are queries only, never keys, so their content is irrelevant
        x = cells.new_zeros(batch, agents, steps, dim).masked_scatter(shown[..., None], cells)  # [B, N, T_c, D]
        x = x + self.step_embedding[kept].to(x.dtype)
        x = x.reshape(batch * agents, steps, dim)
        x = torch.cat([x, self.class_token.to(x.dtype).expand(batch * agents, 1, dim)], dim=1)  # [B * N, T_c + 1, D]
        key_mask = F.pad(shown.reshape(batch * agents, steps), (0, 1), value=True)  # [B * N, T_c + 1]
        for layer in self.layers:
            x = layer(x, key_mask)
        return self.norm(x[:, -1]).view(batch, agents, dim)  # [B, N, D]


class AgentLaneEncoder(nn.Module):
    """Each agent attends to the map segments whose middle lies within ``radius`` metres of its anchor.

    A segment joins two consecutive valid points of a polyline; it is described by its vector and
    the position of its middle, both in the agent's frame, and by its polyline type.
    ``forward(x [B, N, D], frames, map_points [B, S, P, 2], map_valid [B, S, P], map_type [B, S])``
    returns [B, N, D].
    """

    def __init__(self, dim: int, num_heads: int, dropout: float, radius: float, num_polyline_types: int, position_scale: float):
        super().__init__()
        self.radius = radius
        self.num_polyline_types = num_polyline_types
        self.position_scale = position_scale
        self.lane_embedding = MultiInputEmbedding([2, 2], dim, num_polyline_types + 1)
        self.block = EdgeAttentionBlock(dim, num_heads, dropout)

    def forward(
        self, x: torch.Tensor, frames: AgentFrames, map_points: torch.Tensor, map_valid: torch.Tensor, map_type: torch.Tensor
    ) -> torch.Tensor:
        batch, agents, dim = x.shape
        points = torch.where(map_valid[..., None], map_points, map_points.new_zeros(()))  # [B, S, P, 2]
        segment_valid = (map_valid[:, :, 1:] & map_valid[:, :, :-1]).flatten(1)  # [B, L = S * (P - 1)]
        start, end = points[:, :, :-1].flatten(1, 2), points[:, :, 1:].flatten(1, 2)  # [B, L, 2]
        middle = 0.5 * (start + end)  # [B, L, 2]
        segment_type = _type_index(map_type, self.num_polyline_types)[:, :, None]
        segment_type = segment_type.expand(-1, -1, map_points.shape[2] - 1).flatten(1)  # [B, L]
        distance = torch.linalg.vector_norm(middle[:, None] - frames.origin[:, :, None], dim=-1)  # [B, N, L]
        pairs = frames.valid[:, :, None] & segment_valid[:, None] & (distance < self.radius)  # [B, N, L]
        b, i, segment = pairs.nonzero(as_tuple=True)  # [E]
        cos, sin = frames.cos[b, i], frames.sin[b, i]  # [E]
        vector = to_frame(end[b, segment] - start[b, segment], cos, sin)  # [E, 2], metres
        relative = to_frame(middle[b, segment] - frames.origin[b, i], cos, sin) / self.position_scale  # [E, 2]
        memory = self.lane_embedding([vector, relative], segment_type[b, segment])  # [E, D]
        return self.block(x.reshape(batch * agents, dim), b * agents + i, memory=memory).view(batch, agents, dim)


class LocalEncoder(nn.Module):
    """Agent-agent attention per step, temporal transformer, agent-lane attention: [B, N, D] per agent."""

    def __init__(
        self, dim: int, num_heads: int, dropout: float, num_temporal_layers: int, local_radius: float, max_steps: int,
        num_agent_types: int, num_polyline_types: int, position_scale: float, size_scale: float,
    ):  # fmt: skip
        super().__init__()
        self.agent_agent = AgentAgentEncoder(dim, num_heads, dropout, local_radius, num_agent_types, position_scale, size_scale)
        self.temporal = TemporalEncoder(dim, num_heads, dropout, num_temporal_layers, max_steps)
        self.agent_lane = AgentLaneEncoder(dim, num_heads, dropout, local_radius, num_polyline_types, position_scale)

    def forward(
        self, input_states: torch.Tensor, shown: torch.Tensor, agent_type: torch.Tensor, frames: AgentFrames,
        map_points: torch.Tensor, map_valid: torch.Tensor, map_type: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        cells = self.agent_agent(input_states, shown, agent_type, frames)  # [M, D]
        x = self.temporal(cells, shown)  # [B, N, D]
        return self.agent_lane(x, frames, map_points, map_valid, map_type)  # [B, N, D]


class GlobalInteractor(nn.Module):
    """Attention among all agents with an anchor, the other's relative pose as edge feature; then K modes.

    ``forward(x [B, N, D], frames) -> [B, N, K, D]``. The edge from j to i is j's anchor position
    (/ ``position_scale``) and heading in i's frame.
    """

    def __init__(self, dim: int, num_heads: int, dropout: float, num_layers: int, num_modes: int, position_scale: float):
        super().__init__()
        self.num_modes = num_modes
        self.position_scale = position_scale
        self.relative_embedding = MultiInputEmbedding([2, 2], dim)
        self.blocks = nn.ModuleList(EdgeAttentionBlock(dim, num_heads, dropout, edge_features=True) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)
        self.mode_projection = nn.Linear(dim, num_modes * dim)

    def forward(self, x: torch.Tensor, frames: AgentFrames) -> torch.Tensor:
        batch, agents, dim = x.shape
        others = ~torch.eye(agents, dtype=torch.bool, device=x.device)
        pairs = frames.valid[:, :, None] & frames.valid[:, None, :] & others  # [B, i, j]
        b, i, j = pairs.nonzero(as_tuple=True)  # [E]
        cos_i, sin_i, cos_j, sin_j = frames.cos[b, i], frames.sin[b, i], frames.cos[b, j], frames.sin[b, j]
        relative = to_frame(frames.origin[b, j] - frames.origin[b, i], cos_i, sin_i) / self.position_scale  # [E, 2]
        relative_heading = torch.stack([cos_j * cos_i + sin_j * sin_i, sin_j * cos_i - cos_j * sin_i], dim=-1)  # [E, 2]
        edge = self.relative_embedding([relative, relative_heading])  # [E, D]
        receiver, sender = b * agents + i, b * agents + j
        h = x.reshape(batch * agents, dim)
        for block in self.blocks:
            h = block(h, receiver, sender=sender, edge=edge)
        return self.mode_projection(self.norm(h)).view(batch, agents, self.num_modes, dim)  # [B, N, K, D]


class StepReadout(nn.Module):
    """``Linear(D, max_steps * width)`` evaluated only for the asked steps.

    ``forward(x [..., D], steps [T'] int64) -> [..., T', width]``; row ``t`` of the weight belongs to
    step ``t`` whatever subset is decoded.
    """

    def __init__(self, dim: int, max_steps: int, width: int = 2):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(max_steps, width, dim))
        self.bias = nn.Parameter(torch.zeros(max_steps, width))
        bound = math.sqrt(6.0 / (dim + max_steps * width))  # Xavier-uniform of the full Linear
        nn.init.uniform_(self.weight, -bound, bound)

    def forward(self, x: torch.Tensor, steps: torch.Tensor) -> torch.Tensor:
        weight, bias = self.weight[steps], self.bias[steps]  # [T', W, D], [T', W]
        return F.linear(x, weight.flatten(0, 1), bias.flatten()).unflatten(-1, weight.shape[:2])  # [..., T', W]


class MultimodalDecoder(nn.Module):
    """Per agent and mode: Laplace offsets and scales per decoded step, in the agent's frame, and a logit.

    ``forward(local [B, N, D], modes [B, N, K, D], steps [T'])`` returns ``offset`` (metres) and
    ``scale`` (metres, > ``min_scale``) [B, N, K, T', 2] and ``mode_logits`` [B, N, K].
    """

    def __init__(self, dim: int, max_steps: int, position_scale: float, min_scale: float):
        super().__init__()
        self.position_scale = position_scale
        self.min_scale = min_scale
        self.aggregate = nn.Sequential(nn.Linear(2 * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True))
        self.loc = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True))
        self.loc_readout = StepReadout(dim, max_steps)
        self.scale = nn.Sequential(nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True))
        self.scale_readout = StepReadout(dim, max_steps)
        self.probability = nn.Sequential(
            nn.Linear(2 * dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            nn.Linear(dim, dim), nn.LayerNorm(dim), nn.ReLU(inplace=True),
            nn.Linear(dim, 1),
        )  # fmt: skip

    def reset_offsets(self) -> None:
        """Zero the last offset layer: every mode predicts the anchor until trained."""
        nn.init.zeros_(self.loc_readout.weight)
        nn.init.zeros_(self.loc_readout.bias)

    def forward(self, local: torch.Tensor, modes: torch.Tensor, steps: torch.Tensor) -> dict[str, torch.Tensor]:
        both = torch.cat([modes, local[:, :, None].expand_as(modes)], dim=-1)  # [B, N, K, 2D]
        mode_logits = self.probability(both).squeeze(-1)  # [B, N, K]
        h = self.aggregate(both)  # [B, N, K, D]
        offset = self.loc_readout(self.loc(h), steps) * self.position_scale  # [B, N, K, T', 2]
        scale = F.elu(self.scale_readout(self.scale(h), steps)) + 1.0 + self.min_scale  # [B, N, K, T', 2]
        return {"offset": offset, "scale": scale, "mode_logits": mode_logits}


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, std=0.02)


class HiVT(nn.Module):
    """HiVT with marginal, per-agent predictions of every agent (see the module docstring).

    ``forward(batch, steps=None)`` reads ``input_states`` [B, N, T, F] (FEATURES order; only cells
    where ``shown`` is True are read), ``shown`` [B, N, T] bool, ``agent_mask`` [B, N],
    ``agent_type`` [B, N] (-1 padding), ``history_steps`` [B], ``map_points`` [B, S, P, 2],
    ``map_valid`` [B, S, P], ``map_type`` [B, S]; ``steps`` [T'] int64 are the steps to decode (None:
    all T); ``agents`` None (the backbone's own set) or ``"all"`` are the same here: HiVT decodes
    every row. Returns, for K modes and all N agents:

    * ``loc``    [B, K, N, T', 2]  Laplace locations, scene-frame metres: anchor + offset, the anchor
                                   ``anchor="extrapolated"`` (default) the per-cell constant-velocity
                                   anchor of ``rmp.masking.anchor_positions``, ``"last"`` the agent's
                                   frame origin (its last shown history cell), as the original HiVT
    * ``scale``  [B, K, N, T', 2]  Laplace scales b (metres, > 0) along each agent's own axes
                                   (along and left of ``anchor_heading``), not the scene's
    * ``mode_logits`` [B, N, K]    per-agent (marginal) unnormalised mode log-probabilities
    * ``steps``  [T'] int64        the decoded step indices
    * ``anchor`` [B, N, 2], ``anchor_heading`` [B, N]  each agent's frame (scene metres, radians);
                                   zero for an agent with no shown cell

    An agent with no shown cell gets finite outputs that nothing else depends on.
    """

    encoder_prefixes: tuple[str, ...] = ("local_encoder.", "global_interactor.")
    joint = False

    def __init__(
        self,
        embed_dim: int = 64,
        num_heads: int = 8,
        num_temporal_layers: int = 4,
        num_global_layers: int = 3,
        dropout: float = 0.1,
        num_modes: int = 6,
        local_radius: float = 50.0,
        max_steps: int = 128,
        num_agent_types: int = len(AgentType),
        num_polyline_types: int = len(PolylineType),
        position_scale: float = 10.0,
        size_scale: float = 5.0,
        min_scale: float = 1e-3,
        anchor: str = "extrapolated",
    ):
        super().__init__()
        if anchor not in ("extrapolated", "last"):
            raise ValueError(f"anchor must be 'extrapolated' (rmp.masking.anchor_positions) or 'last' (the frame origin), got {anchor!r}")
        self.anchor = anchor
        self.num_modes = num_modes
        self.max_steps = max_steps
        self.local_encoder = LocalEncoder(
            embed_dim, num_heads, dropout, num_temporal_layers, local_radius, max_steps, num_agent_types,
            num_polyline_types, position_scale, size_scale,
        )  # fmt: skip
        self.global_interactor = GlobalInteractor(embed_dim, num_heads, dropout, num_global_layers, num_modes, position_scale)
        self.decoder = MultimodalDecoder(embed_dim, max_steps, position_scale, min_scale)
        self.apply(_init_weights)
        nn.init.normal_(self.local_encoder.temporal.class_token, std=0.02)
        nn.init.normal_(self.local_encoder.temporal.step_embedding, std=0.02)
        self.decoder.reset_offsets()

    def forward(
        self, batch: Mapping[str, torch.Tensor], steps: torch.Tensor | None = None, agents: str | None = None
    ) -> dict[str, torch.Tensor]:
        if agents not in (None, "all"):
            raise ValueError(f"agents must be None (the backbone's own set) or 'all', got {agents!r}")
        input_states, shown, agent_mask, agent_type, history_steps = _check_batch(batch, self.max_steps)
        steps = check_steps(steps, input_states.shape[2], input_states.device)  # [T']
        shown = shown & agent_mask[:, :, None]  # [B, N, T]
        # the one place the states are read: hidden cells become zeros, whatever they held
        input_states = torch.where(shown[..., None], input_states, input_states.new_zeros(()))
        frames = agent_frames(input_states, shown, history_steps)
        local = self.local_encoder(
            input_states, shown, agent_type, frames, batch["map_points"], batch["map_valid"].bool(), batch["map_type"]
        )  # [B, N, D]
        modes = self.global_interactor(local, frames)  # [B, N, K, D]
        decoded = self.decoder(local, modes, steps)
        cos, sin = frames.cos[:, :, None, None], frames.sin[:, :, None, None]  # [B, N, 1, 1]
        if self.anchor == "extrapolated":  # per cell: the nearest shown cell moved on by its shown motion
            base, _, _ = anchor_positions(input_states[..., :2], shown, steps)  # [B, N, T', 2]
            base = base[:, :, None]  # [B, N, 1, T', 2]
        else:  # the agent's frame origin (its last shown history cell)
            base = frames.origin[:, :, None, None]
        loc = base + from_frame(decoded["offset"], cos, sin)  # [B, N, K, T', 2]
        return {
            "loc": loc.permute(0, 2, 1, 3, 4),  # [B, K, N, T', 2]
            "scale": decoded["scale"].permute(0, 2, 1, 3, 4),  # [B, K, N, T', 2]
            "mode_logits": decoded["mode_logits"],  # [B, N, K]
            "steps": steps,
            "anchor": frames.origin,  # [B, N, 2]
            "anchor_heading": frames.heading,  # [B, N]
        }


HiVT64 = partial(HiVT, embed_dim=64)
HiVT128 = partial(HiVT, embed_dim=128)


_REQUIRED = ("input_states", "shown", "agent_mask", "agent_type", "history_steps", "map_points", "map_valid", "map_type")


def _check_batch(batch: Mapping[str, torch.Tensor], max_steps: int) -> tuple[torch.Tensor, ...]:
    """The agent tensors of a batch, with a clear error when one is missing or misshapen."""
    missing = [key for key in _REQUIRED if key not in batch]
    if missing:
        raise KeyError(f"HiVT needs batch keys {missing} (input_states / shown come from rmp.masking)")
    input_states, shown = batch["input_states"], batch["shown"]
    agent_mask, agent_type, history_steps = batch["agent_mask"], batch["agent_type"], batch["history_steps"]
    if input_states.ndim != 4 or input_states.shape[-1] != NUM_FEATURES:
        raise ValueError(f"input_states has shape {tuple(input_states.shape)}, expected [B, N, T, {NUM_FEATURES}]")
    batch_size, agents, steps, _ = input_states.shape
    if steps > max_steps:
        raise ValueError(f"input has {steps} steps, more than max_steps={max_steps} of this model")
    if shown.shape != (batch_size, agents, steps):
        raise ValueError(f"shown has shape {tuple(shown.shape)}, expected {(batch_size, agents, steps)}")
    if agent_mask.shape != (batch_size, agents) or agent_type.shape != (batch_size, agents):
        raise ValueError(f"agent_mask {tuple(agent_mask.shape)} / agent_type {tuple(agent_type.shape)} do not match [B, N] = {(batch_size, agents)}")
    if history_steps.shape != (batch_size,):
        raise ValueError(f"history_steps has shape {tuple(history_steps.shape)}, expected ({batch_size},)")
    map_points, map_valid, map_type = batch["map_points"], batch["map_valid"], batch["map_type"]
    if map_points.ndim != 4 or map_points.shape[0] != batch_size or map_points.shape[-1] != 2:
        raise ValueError(f"map_points has shape {tuple(map_points.shape)}, expected [{batch_size}, S, P, 2]")
    if map_valid.shape != map_points.shape[:3] or map_type.shape != map_points.shape[:2]:
        raise ValueError(f"map_valid {tuple(map_valid.shape)} / map_type {tuple(map_type.shape)} do not match map_points {tuple(map_points.shape)}")
    return input_states, shown.bool(), agent_mask.bool(), agent_type, history_steps
