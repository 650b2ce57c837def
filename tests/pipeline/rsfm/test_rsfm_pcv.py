"""The RSfM paper's comparison on rendered frames: two beams of the pcv scene through the fukushima housing,
refractive against conventional reconstruction (pipeline.synth renders the frames)."""

import importlib.util

import pytest

from pipeline import presets

pytestmark = pytest.mark.skipif(importlib.util.find_spec("pipeline.synth") is None,
                                reason="pipeline.synth (the renderer) is not available")
SCALE = 0.5  # 640 x 480 frames: the CPU renders them in seconds
MAX_ANGLE_ERROR_DEG = 0.3


@pytest.fixture(scope="module")
def experiment():
    from pipeline.rsfm import evaluate

    cam = presets.make("fukushima").cameras[0].scaled(SCALE)
    renders = evaluate.render_pcv_pair(cam, evaluate.pcv_pair_poses(yaw_deg=35.0), beam_angle_deg=60.0)
    return evaluate.pcv_beam_experiment(cam, renders)


def test_refractive_beam_angle(experiment):
    r = experiment["refractive"]
    # Against the same estimator on the true surface points of the same pixels (the estimator's own bias
    # on the visible faces cancels); the scene's design angle is reported beside it.
    assert abs(r["beam_angle_error_vs_true_points_deg"]) < MAX_ANGLE_ERROR_DEG, r
    assert r["rotation_error_deg"] < 0.1 and r["direction_error_deg"] < 0.3


def test_refractive_points_beat_the_conventional_ones(experiment):
    r = experiment["refractive"]["cloud"]
    air = experiment["conventional"]["air"]["cloud"]
    water = experiment["conventional"]["water"]["cloud"]
    assert r["aligned_rms_rel"] < 0.02
    assert air["aligned_rms_rel"] > 5 * r["aligned_rms_rel"]
    assert water["aligned_rms_rel"] > r["aligned_rms_rel"]
    for mode in ("air", "water"):
        c = experiment["conventional"][mode]
        assert abs(c["beam_angle_error_vs_true_points_deg"]) > abs(experiment["refractive"]["beam_angle_error_vs_true_points_deg"])


def test_enhancement_gives_more_good_matches(experiment):
    m = experiment["matches"]
    assert m["enhanced_good"] > 2 * m["raw_good"]
    assert m["enhanced_good"] / m["enhanced"] > 0.9
