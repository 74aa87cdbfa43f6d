"""The anchored decoder: instance queries initialised from classical clusters.

One instance per cluster (every cluster, none dropped), its point queries at the cluster's
fused points. Each cascaded layer: self-attention among instances, cross-attention of each
instance to the encoded elements of all trips, cross-attention of every point query to the
cluster's member elements' own points (with a learned distance bias per head, and the
attention-weighted member offset fed back explicitly), intra-instance self-attention, a
feed-forward block; then a shared head adds a residual to every point.

Crosswalks are refined as four corners: their point queries sit N_p/4 per side of the
classical quadrilateral, the residuals at the corner slots move the corners, and the
quadrilateral is re-sampled, so corners stay sharp. Confidence is a learned logit added to
a prior computed from cluster support (support / trips that could have seen it), not a
replacement for it.
"""

from __future__ import annotations

import math
from typing import NamedTuple, cast

import torch
from torch import nn

from egcvmap_stream.model.blocks import (
    MLP,
    Attention,
    FeedForward,
    StackedLinear,
    key_padding_mask,
    sinusoidal,
)
from egcvmap_stream.model.config import ModelConfig
from egcvmap_stream.model.decoder import LayerPrediction
from egcvmap_stream.model.features import CROSSWALK_INDEX, AnchorTensors, ring_from_corners

#: Normalised units per unit of residual-head output (6 m on a 60 m tile).
OFFSET_SCALE = 0.1
#: Logit given to classes other than the cluster's own.
OTHER_CLASS_LOGIT = -20.0
SUPPORT_FEATURES = 7
SHAPE_FEATURES = 4
#: Member attention runs per bucket of clusters by member count (up to 2, up to 5, more),
#: each padded to its own largest cluster only: padding every cluster to the tile's largest
#: would make most keys padding (a tile's clusters hold 1 to 10 members).
MEMBER_BUCKETS = (2, 5)


class MemberGroup(NamedTuple):
    """Clusters of one member-count bucket: ``rows`` (G,) into the flattened (B*C) clusters;
    ``key_index`` (G, S) into the packed member tokens; ``mask`` (G, S) real keys (at least one
    per row); ``points`` (G, S, 2) the keys' points; ``far`` (G, 1, 1, S) ``-inf`` at padding
    keys and 0 at real ones, added to the attention logits (``None``: no padding keys)."""

    rows: torch.Tensor
    key_index: torch.Tensor
    mask: torch.Tensor
    points: torch.Tensor
    far: torch.Tensor | None


class MemberKeys(NamedTuple):
    """The member points every point query attends to: ``tokens`` (R, d), one per sampled
    point of every real member (padding members get none), and the buckets that gather them;
    ``rows`` (N,) the buckets' rows one after the other, ``restore`` (N,) the index that puts
    rows gathered in that order back in cluster order (``None``: they are in order), and
    ``key_index`` every bucket's ``key_index`` flattened, one after the other (see
    :func:`member_keys`)."""

    tokens: torch.Tensor
    groups: tuple[MemberGroup, ...]
    rows: torch.Tensor
    restore: torch.Tensor | None
    key_index: torch.Tensor


def member_keys(tokens: torch.Tensor, groups: tuple[MemberGroup, ...]) -> MemberKeys:
    """The keys of ``tokens`` bucketed as ``groups``, with the indices every layer uses."""
    rows = torch.cat([group.rows for group in groups])
    in_order = len(groups) == 1 and bool((rows == torch.arange(len(rows), device=rows.device)).all())
    restore = None if in_order else torch.argsort(rows)
    key_index = torch.cat([group.key_index.reshape(-1) for group in groups])
    return MemberKeys(tokens, groups, rows, restore, key_index)


def member_groups(
    member_points: torch.Tensor, member_mask: torch.Tensor, bounds: tuple[int, ...] = MEMBER_BUCKETS
) -> tuple[torch.Tensor, tuple[MemberGroup, ...]]:
    """Bucket clusters by member count. ``member_points`` (N, M, K, 2), ``member_mask`` (N, M)
    with real members first. Returns the real-member mask used (every row keeps slot 0, so a
    padded cluster still has a key and stays finite) and the groups, keys in (member, point)
    order as in the padded layout."""
    n, m, k, _ = member_points.shape
    real = member_mask.clone()
    real[:, 0] = True
    counts = real.sum(-1)
    packed = (torch.cumsum(real.reshape(-1), 0) - 1).reshape(n, m)  # member's index among real ones
    point = torch.arange(k, device=member_points.device)
    groups = []
    lower = 0
    for upper in (*bounds, m):
        rows = torch.nonzero((counts > lower) & (counts <= upper)).squeeze(-1)
        lower = upper
        if rows.numel() == 0:
            continue
        width = int(counts[rows].max())
        mask = real[rows, :width]
        index = (packed[rows, :width].clamp_min(0) * k)[..., None] + point
        index = torch.where(mask[..., None], index, 0)
        key_mask = mask[..., None].expand(len(rows), width, k).reshape(len(rows), width * k)
        far = None
        if not bool(key_mask.all()):
            far = torch.zeros(key_mask.shape, dtype=member_points.dtype, device=member_points.device)
            far = far.masked_fill(~key_mask, float("-inf"))[:, None, None]
        groups.append(
            MemberGroup(
                rows,
                index.reshape(len(rows), width * k),
                key_mask,
                member_points[rows, :width].reshape(len(rows), width * k, 2),
                far,
            )
        )
        if upper >= m:
            break
    return real, tuple(groups)


def quad_samples(corners: torch.Tensor, n: int) -> torch.Tensor:
    """(..., 4, 2) -> (..., n, 2): n/4 evenly spaced points per side, corner k at index k*n/4."""
    per_side = n // 4
    t = torch.arange(per_side, dtype=corners.dtype, device=corners.device) / per_side
    nxt = torch.roll(corners, -1, dims=-2)
    pts = corners.unsqueeze(-2) + t[:, None] * (nxt - corners).unsqueeze(-2)  # (..., 4, n/4, 2)
    return pts.flatten(-3, -2)


def support_features(anchors: AnchorTensors) -> torch.Tensor:
    """(B, C, 7) cluster-support descriptors the confidence prior and the queries use."""
    n = anchors.n_trips.clamp_min(1.0)[:, None].expand_as(anchors.support)
    obs = anchors.observed.clamp_min(1.0)
    ratio = (anchors.support / obs).clamp(0.0, 1.0)
    classical = (anchors.support / (obs + 1.0)).clamp(0.02, 0.98)  # the classical fuser's score
    return torch.stack(
        [
            torch.log(classical / (1.0 - classical)),
            ratio,
            anchors.support / n,
            obs / n,
            torch.log1p(anchors.support),
            torch.log1p(n),
            (anchors.support <= 1).to(ratio.dtype),
        ],
        dim=-1,
    )


def shape_features(anchors: AnchorTensors) -> torch.Tensor:
    """(B, C, 4): member spread (m), anchor length, member length relative to it, share of the
    anchor's points near the tile edge; scalars a short phantom or a cut line stands out by."""
    real = anchors.member_mask.to(anchors.points.dtype)
    n_real = real.sum(-1).clamp_min(1)
    spread = ((anchors.member_points - anchors.points[:, :, None]).abs().sum(-1).mean(-1) * real).sum(
        -1
    ) / n_real
    length = (anchors.points[:, :, 1:] - anchors.points[:, :, :-1]).norm(dim=-1).sum(-1)
    member_len = (
        (anchors.member_points[:, :, :, 1:] - anchors.member_points[:, :, :, :-1]).norm(dim=-1).sum(-1)
    )
    relative = (member_len * real).sum(-1) / n_real / length.clamp_min(1e-3)
    edge = torch.minimum(anchors.points, 1.0 - anchors.points).min(dim=-1).values
    near_edge = (edge < 1.0 / 60.0).to(anchors.points.dtype).mean(-1)
    return torch.stack([spread * 60.0, length * 2.0, relative.clamp_max(3.0), near_edge], dim=-1)


class MemberAttention(nn.Module):
    """Each point query attends to the points of its cluster's member elements."""

    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, h = config.d_model, config.n_heads
        self.h = h
        self.norm = nn.LayerNorm(d)
        self.q = nn.Linear(d, d)
        self.k = nn.Linear(d, d)
        self.v = nn.Linear(d, d)
        # distance scales from 1 m to 4 m (normalised by the 60 m tile) across heads
        self.log_sigma = nn.Parameter(torch.log(torch.linspace(1.0, 4.0, h) / 60.0))
        self.out = nn.Linear(d + 2 * h, d)
        self._kv = StackedLinear(self.k, self.v)

    def forward(self, q: torch.Tensor, ref: torch.Tensor, keys: MemberKeys) -> torch.Tensor:
        """``q`` (N, P, d), ``ref`` (N, P, 2); each row attends to its cluster's keys only."""
        n, p, d = q.shape
        h, dh = self.h, d // self.h
        # the logits' 1/sqrt(dh) applied to the queries: a power of two for the model's 16
        # dimensions per head, so every logit is the same
        queries = self.q(self.norm(q)) / math.sqrt(dh)
        sigma = torch.exp(self.log_sigma)[None, :, None, None]
        sigma2 = torch.exp(2.0 * self.log_sigma)[None, :, None, None]
        # every bucket's queries, references and keys gathered in one step each
        sizes = [len(group.rows) for group in keys.groups]
        key_sizes = [group.key_index.numel() for group in keys.groups]
        grouped_q = queries.index_select(0, keys.rows).split(sizes)
        grouped_ref = ref.index_select(0, keys.rows).split(sizes)
        grouped_kv = self._kv(keys.tokens).index_select(0, keys.key_index).split(key_sizes)
        parts = []
        for group, qg, r, kv in zip(keys.groups, grouped_q, grouped_ref, grouped_kv, strict=True):
            g, s = group.key_index.shape
            qh = qg.view(g, p, h, dh).transpose(1, 2)
            kv = kv.view(g, s, 2, h, dh)
            kh, vh = kv[:, :, 0].transpose(1, 2), kv[:, :, 1].transpose(1, 2)
            dx = r[:, :, None, 0] - group.points[:, None, :, 0]
            dy = r[:, :, None, 1] - group.points[:, None, :, 1]
            dist2 = dx * dx + dy * dy  # (G, P, S)
            logits = qh @ kh.transpose(-1, -2) - dist2[:, None] / (2.0 * sigma2)  # (G, h, P, S)
            if group.far is not None:
                # padding keys weigh 0; masked on the logits, not the distances, so that no
                # infinite distance reaches the distance scales' gradient (inf * 0 is NaN)
                logits = logits + group.far
            weights = logits.softmax(dim=-1)
            # values and the attention-weighted key points in one product
            parts.append(weights @ torch.cat([vh, group.points[:, None].expand(g, h, s, 2)], dim=-1))
        pooled = torch.cat(parts)  # (N, h, P, dh + 2), rows in bucket order
        if keys.restore is not None:
            pooled = pooled.index_select(0, keys.restore)
        values = pooled[..., :dh].transpose(1, 2).reshape(n, p, d)
        offsets = ((pooled[..., dh:] - ref[:, None]) / sigma).permute(0, 2, 1, 3).reshape(n, p, 2 * h)
        return q + self.out(torch.cat([values, offsets], dim=-1))


class AnchoredLayer(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        d, h, p = config.d_model, config.n_heads, config.dropout
        self.inter = Attention(d, h, p)
        self.context = Attention(d, h, p)
        self.members = MemberAttention(config)
        self.intra = Attention(d, h, p)
        self.ffn = FeedForward(d, config.ffn_dim, p)

    def forward(
        self,
        q: torch.Tensor,
        pos: torch.Tensor,
        ref: torch.Tensor,
        instance_mask: torch.Tensor | None,
        memory: torch.Tensor,
        memory_mask: torch.Tensor | None,
        keys: MemberKeys,
    ) -> torch.Tensor:
        """``instance_mask`` / ``memory_mask``: :func:`~egcvmap_stream.model.blocks.key_padding_mask`
        of the instances (at least one real per row) and of the memory."""
        b, c, p, d = q.shape
        inst = q.mean(dim=2)
        inst_pos = pos.mean(dim=2)
        delta = self.inter(inst, mask=instance_mask, query_pos=inst_pos, key_pos=inst_pos) - inst
        delta = delta + self.context(inst, memory, memory_mask, query_pos=inst_pos) - inst
        q = q + delta[:, :, None]
        point_pos = pos.reshape(b * c, p, d)
        x = self.members((q + pos).reshape(b * c, p, d), ref.reshape(b * c, p, 2), keys)
        x = self.intra(x, query_pos=point_pos, key_pos=point_pos)
        return self.ffn(x).reshape(b, c, p, d)


class AnchoredDecoder(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        if config.n_points % 4:
            raise ValueError("anchored decoding needs n_points divisible by 4 (crosswalk sides)")
        d, f = config.d_model, config.pe_frequencies
        self.config = config
        geo_in = config.n_points * 2 * 2 * f
        self.instance = MLP([config.n_classes + SUPPORT_FEATURES + SHAPE_FEATURES + geo_in, d, d])
        self.point_queries = nn.Parameter(torch.randn(config.n_classes, config.n_points, d) * 0.02)
        self.point_pos = MLP([2 * 2 * f, d, d])
        self.member_embed = MLP([2 * 2 * f, d, d])
        self.member_trip = nn.Embedding(config.max_trips, d) if config.trip_encoding else None
        self.member_index = nn.Embedding(config.n_points, d)
        self.layers = nn.ModuleList(AnchoredLayer(config) for _ in range(config.decoder_layers))
        self.norm = nn.LayerNorm(d)
        self.point_head = MLP([d, d, 2])
        self.confidence_head = MLP([d, d, 1])
        self.prior = nn.Linear(SUPPORT_FEATURES, config.n_classes)
        for head in (cast(nn.Linear, self.point_head[-1]), cast(nn.Linear, self.confidence_head[-1])):
            nn.init.zeros_(head.weight)
            nn.init.zeros_(head.bias)
        with torch.no_grad():  # start from the classical score, support / (observed_by + 1)
            self.prior.weight.zero_()
            self.prior.weight[:, 0] = 1.0
            self.prior.bias.zero_()

    def forward(
        self, anchors: AnchorTensors, memory: torch.Tensor, memory_mask: torch.Tensor
    ) -> tuple[tuple[LayerPrediction, ...], torch.Tensor]:
        """Returns per-layer predictions and the final crosswalk corners (B, C, 4, 2)."""
        cfg = self.config
        b, c, p, _ = anchors.points.shape
        m = anchors.member_points.shape[2]
        f = cfg.pe_frequencies
        is_cw = (anchors.classes == CROSSWALK_INDEX)[..., None, None]
        onehot = nn.functional.one_hot(anchors.classes, cfg.n_classes).to(anchors.points.dtype)
        sup = support_features(anchors)
        geo = sinusoidal(anchors.points.reshape(b, c, p * 2), f)
        inst = self.instance(torch.cat([onehot, sup, shape_features(anchors), geo], dim=-1))
        q = inst[:, :, None] + self.point_queries[anchors.classes]
        corners = anchors.corners
        ref = torch.where(is_cw, quad_samples(corners, p), anchors.points)

        stride = cfg.member_stride
        member_points = anchors.member_points[:, :, :, ::stride]
        k = member_points.shape[3]
        real, groups = member_groups(
            member_points.reshape(b * c, m, k, 2), anchors.member_mask.reshape(b * c, m)
        )
        # tokens for the real members' points only; padding members are never attended to
        real_points = member_points.reshape(b * c, m, k, 2)[real]  # (R, K, 2)
        tokens = self.member_embed(sinusoidal(real_points, f)) + self.member_index.weight[::stride][None]
        if self.member_trip is not None:  # which trip each member came from (trip-aware encoding)
            trips = anchors.member_trips.reshape(b * c, m)[real].clamp_max(cfg.max_trips - 1)
            tokens = tokens + self.member_trip(trips)[:, None]
        keys = member_keys(tokens.reshape(-1, tokens.shape[-1]), groups)
        # at least one real key per row, so padded instances stay finite (and are ignored)
        instance_real = anchors.mask.clone()
        instance_real[:, 0] = True
        instance_mask = key_padding_mask(instance_real, q.dtype)
        memory_attention_mask = key_padding_mask(memory_mask, memory.dtype)

        prior = self.prior(sup).gather(-1, anchors.classes[..., None]).squeeze(-1)
        outputs = []
        for layer in self.layers:
            pos = self.point_pos(sinusoidal(ref.detach(), f))
            q = layer(q, pos, ref.detach(), instance_mask, memory, memory_attention_mask, keys)
            qn = self.norm(q)
            moved = ref + OFFSET_SCALE * self.point_head(qn)
            corners = torch.where(is_cw, moved[:, :, :: p // 4], corners)
            ref = torch.where(is_cw, quad_samples(corners, p), moved)
            points = torch.where(is_cw, ring_from_corners(corners, p), ref)
            score = prior + self.confidence_head(qn.mean(dim=2)).squeeze(-1)
            logits = torch.full((b, c, cfg.n_classes), OTHER_CLASS_LOGIT, dtype=q.dtype, device=q.device)
            logits = logits.scatter(-1, anchors.classes[..., None], score[..., None])
            outputs.append(LayerPrediction(points, logits))
        return tuple(outputs), corners
