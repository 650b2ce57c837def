"""profiling/inpaint_fill.py: its two-sided march and fill rules against the reference inpainting."""

import numpy as np

from profiling.inpaint_fill import BLEND_RATIOS, FAR, fill_rules
from tests.reference import stitch_ref

H, W, STEPS = 48, 96, 10


def test_the_farther_rule_is_the_reference_inpainting_and_interp_lies_between(rng):
    """Also: each blend rule is interp where the sides are within its ratio, else the farther side."""
    depth = np.full((H, W), FAR, np.float32)
    filled = rng.random((H, W)) < 0.15
    depth[filled] = rng.uniform(0.5, 8.0, filled.sum())
    depth[rng.random((H, W)) < 0.02] = np.nan  # a hole too
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    baselines = np.stack([rng.normal(0, 0.05, 3), rng.normal(0, 0.05, 3)])
    axes = np.stack([axis, -axis])
    rows, cols, found, steps = stitch_ref.march_parallax(depth, baselines, axes, STEPS, FAR)
    assert len(rows) == np.count_nonzero(~(depth < FAR))
    rules = fill_rules(found, steps)
    want = stitch_ref.inpaint_parallax(depth, baselines, axes, STEPS, blend_ratio=1.0)[rows, cols]
    np.testing.assert_array_equal(rules["farther"], want)
    both = (found[0] > 0) & (found[1] > 0)
    assert 0.05 < both.mean() < 0.95
    assert np.all((steps > 0) == (found > 0)) and steps.max() <= STEPS
    lo, hi = rules["nearer"], rules["farther"]
    assert np.all(lo <= hi) and np.all(lo[~both] == hi[~both])
    assert np.all((rules["interp"] >= lo * (1 - 1e-12)) & (rules["interp"] <= hi * (1 + 1e-12)))
    # equal steps on both sides: the harmonic mean of the two distances
    same = both & (steps[0] == steps[1])
    assert same.any()
    np.testing.assert_allclose(rules["interp"][same], 2.0 / (1.0 / found[0, same] + 1.0 / found[1, same]))
    ratio = np.where(both, hi / np.where(both, lo, 1.0), 1.0)
    for r in BLEND_RATIOS:
        blend = rules[f"blend{r:g}"]
        close = both & (ratio < r)
        assert close.any() and (both & ~close).any()
        np.testing.assert_array_equal(blend[close], rules["interp"][close])
        np.testing.assert_array_equal(blend[~close], hi[~close])
