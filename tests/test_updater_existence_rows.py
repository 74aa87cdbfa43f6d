"""The existence test of many elements in one compiled pass against ``advance``, row by row."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from egcvmap_stream.domain import ELEMENT_CLASSES, ElementClass
from egcvmap_stream.geometry.kernels import warm_up
from egcvmap_stream.updater.existence import (
    ACCEPTED,
    REJECTED,
    UNDECIDED,
    Existence,
    ExistenceConfig,
    advance,
    advance_rows,
    thresholds,
)

# Shares of a pass as the evidence gives them, and exact ones where sums tie.
shares = st.one_of(st.just(0.0), st.just(1.0), st.just(0.5), st.floats(0.0, 1.0, allow_nan=False, width=64))
configs = st.builds(
    ExistenceConfig,
    existence_alpha=st.floats(0.01, 0.2),
    existence_beta=st.floats(0.01, 0.2),
    removal_rate=st.floats(0.01, 0.15),
    prior_detection_stop_line=st.floats(0.05, 0.95),
    prior_weight=st.floats(0.5, 8.0),
    min_detection_rate=st.just(0.2),
    max_detection_rate=st.floats(0.2, 0.99),
)


Case = tuple[ExistenceConfig, list[Existence], list[ElementClass], np.ndarray, np.ndarray]


@st.composite
def cases(draw: st.DrawFn) -> Case:
    config = draw(configs)
    lower, upper = thresholds(config)
    rows, columns = draw(st.integers(0, 6)), draw(st.integers(0, 12))
    states = draw(st.lists(st.builds(
        Existence,
        llr=st.one_of(st.just(0.0), st.just(lower), st.just(upper), st.floats(lower, upper)),
        passes=st.floats(0.0, 40.0), seen=st.just(0.0),
        decision=st.sampled_from([UNDECIDED, ACCEPTED, REJECTED])), min_size=rows, max_size=rows))
    # seen <= passes, as a test keeps them
    states = [Existence(s.llr, s.passes, draw(st.floats(0.0, s.passes)) if s.passes else 0.0, s.decision)
              for s in states]
    classes = draw(st.lists(st.sampled_from(ELEMENT_CLASSES), min_size=rows, max_size=rows))
    hits = np.array(draw(st.lists(st.booleans(), min_size=rows * columns, max_size=rows * columns)),
                    dtype=bool).reshape(rows, columns)
    weights = np.array(draw(st.lists(shares, min_size=rows * columns, max_size=rows * columns)),
                       dtype=np.float64).reshape(rows, columns)
    return config, states, classes, hits, weights


def test_warm_up_compiles_the_sequential_test() -> None:
    warm_up()  # loads or compiles every kernel, this one included
    config = ExistenceConfig()
    div = ElementClass.LANE_DIVIDER
    one = advance_rows([Existence()], [div], np.ones((1, 1), dtype=bool), np.ones((1, 1)), config)
    assert one == [advance(Existence(), div, [True], [1.0], config)]


@settings(max_examples=300, deadline=None)
@given(cases())
def test_every_row_is_advance_of_that_row_bit_for_bit(case: Case) -> None:
    config, states, classes, hits, weights = case
    rows = advance_rows(states, classes, hits, weights, config)
    expected = [advance(s, c, h.tolist(), w.tolist(), config)
                for s, c, h, w in zip(states, classes, hits, weights, strict=True)]
    assert [(r.llr, r.passes, r.seen, r.decision) for r in rows] == \
        [(e.llr, e.passes, e.seen, e.decision) for e in expected]
    assert [tuple(map(type, (r.llr, r.passes, r.seen, r.decision))) for r in rows] == \
        [(float, float, float, int)] * len(rows)  # as stored: the same values of the same types


def test_a_long_run_decides_as_the_per_pass_rule() -> None:
    # Six passes that see a stop line, forty that miss it, twelve that see it again (whole
    # passes, default configuration): accepted by the third, rejected by the 21st, accepted
    # again by the 56th, and every prefix agrees with the per-pass rule.
    config, stop = ExistenceConfig(), ElementClass.STOP_LINE
    hits = np.array([[True] * 6 + [False] * 40 + [True] * 12])
    weights = np.ones(hits.shape)
    decisions = []
    for end in range(1, hits.shape[1] + 1):
        row = advance_rows([Existence()], [stop], hits[:, :end], weights[:, :end], config)[0]
        assert row == advance(Existence(), stop, hits[0, :end].tolist(),
                              weights[0, :end].tolist(), config)
        decisions.append(row.decision)
    assert [decisions.index(ACCEPTED), decisions.index(REJECTED), 55 + decisions[55:].index(ACCEPTED)] == \
        [2, 20, 55]


def test_a_row_without_a_weighed_pass_keeps_its_state() -> None:
    state = Existence(1.5, 3.0, 2.0, UNDECIDED)
    kept = advance_rows([state], [ElementClass.CROSSWALK], np.ones((1, 3), dtype=bool), np.zeros((1, 3)),
                        ExistenceConfig())
    assert kept[0] is state
