"""Hierarchical matching against brute force on small cases."""

from __future__ import annotations

import itertools

import torch

from egcvmap_stream.model.matching import (
    best_corner_ordering,
    cost_matrix,
    hungarian_match,
    orderings,
)

CW = 2


def _brute_point_cost(pred: torch.Tensor, gt: torch.Tensor, closed: bool) -> float:
    p = len(gt)
    options = [gt, gt.flip(0)]
    if closed:
        options = [torch.roll(g, -k, 0) for g in options for k in range(p)]
    return min(float((pred - o).abs().sum(-1).mean()) for o in options)


def test_orderings_cover_both_directions_and_every_start() -> None:
    pts = torch.arange(10.0).reshape(5, 2)
    perms, valid = orderings(pts[None], torch.tensor([True]))
    assert perms.shape == (1, 10, 5, 2) and bool(valid.all())
    got = {tuple(p.flatten().tolist()) for p in perms[0]}
    want = {tuple(torch.roll(o, -k, 0).flatten().tolist()) for o in (pts, pts.flip(0)) for k in range(5)}
    assert got == want
    _, valid_line = orderings(pts[None], torch.tensor([False]))
    assert valid_line[0].tolist() == [True] + [False] * 4 + [True] + [False] * 4


def test_position_cost_is_the_best_ordering_under_l1() -> None:
    g = torch.Generator().manual_seed(0)
    pred = torch.rand((1, 4, 6, 2), generator=g)
    gt = torch.rand((1, 3, 6, 2), generator=g)
    classes = torch.tensor([[0, CW, 1]])
    logits = torch.zeros((1, 4, 3))
    _, position, _, _ = cost_matrix(pred, logits, gt, classes, 0.0, 1.0, 0.25, 2.0)
    for q in range(4):
        for j in range(3):
            expected = _brute_point_cost(pred[0, q], gt[0, j], bool(classes[0, j] == CW))
            assert abs(float(position[0, q, j]) - expected) < 1e-6


def test_hungarian_matches_brute_force_assignment() -> None:
    g = torch.Generator().manual_seed(1)
    for trial in range(5):
        n_q, n_g = 5, 3 + trial % 2
        pred = torch.rand((2, n_q, 4, 2), generator=g)
        logits = torch.randn((2, n_q, 3), generator=g)
        gt = torch.rand((2, n_g, 4, 2), generator=g)
        classes = torch.randint(0, 3, (2, n_g), generator=g)
        gt_mask = torch.ones((2, n_g), dtype=torch.bool)
        gt_mask[1, -1] = False  # padded ground truth in the second sample
        q_mask = torch.ones((2, n_q), dtype=torch.bool)
        q_mask[0, 0] = False  # padded query in the first sample
        total, _, _, _ = cost_matrix(pred, logits, gt, classes, 2.0, 5.0, 0.25, 2.0)
        a = hungarian_match(pred, logits, q_mask, gt, classes, gt_mask)
        for b in range(2):
            qs = [q for q in range(n_q) if q_mask[b, q]]
            gs = [j for j in range(n_g) if gt_mask[b, j]]
            best = min(
                sum(float(total[b, perm[k], gs[k]]) for k in range(len(gs)))
                for perm in itertools.permutations(qs, len(gs))
            )
            sel = a.batch == b
            got = sum(
                float(total[b, p, j]) for p, j in zip(a.pred[sel].tolist(), a.gt[sel].tolist(), strict=True)
            )
            assert abs(got - best) < 1e-5
            assert sorted(a.gt[sel].tolist()) == gs
        # the returned points are the best ordering of each matched ground truth
        for i in range(len(a.batch)):
            b, p, j = int(a.batch[i]), int(a.pred[i]), int(a.gt[i])
            d = float((pred[b, p] - a.points[i]).abs().sum(-1).mean())
            assert abs(d - _brute_point_cost(pred[b, p], gt[b, j], bool(classes[b, j] == CW))) < 1e-6


def test_gate_drops_far_pairs() -> None:
    pred = torch.zeros((1, 2, 4, 2))
    pred[0, 1] += 0.5
    gt = torch.full((1, 1, 4, 2), 0.5)
    a = hungarian_match(
        pred,
        torch.zeros((1, 2, 3)),
        torch.ones((1, 2), dtype=torch.bool),
        gt,
        torch.zeros((1, 1), dtype=torch.long),
        torch.ones((1, 1), dtype=torch.bool),
        gate=0.1,
    )
    assert a.pred.tolist() == [1]
    far = hungarian_match(
        pred[:, :1],
        torch.zeros((1, 1, 3)),
        torch.ones((1, 1), dtype=torch.bool),
        gt,
        torch.zeros((1, 1), dtype=torch.long),
        torch.ones((1, 1), dtype=torch.bool),
        gate=0.1,
    )
    assert len(far.pred) == 0


def test_best_corner_ordering() -> None:
    gt = torch.tensor([[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]])
    pred = gt[:, [2, 1, 0, 3]]  # another start, the other direction
    torch.testing.assert_close(best_corner_ordering(pred, gt), pred)
