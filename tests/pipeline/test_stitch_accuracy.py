"""Stitching accuracy on a rendered tank under water: the physical housing model against a plain in-air DS.

A small version of profiling/eval_stitch.py (which reports the full table): the same frames stitched with
the exact refractive model and with a Double Sphere lens fitted to each camera in air (housing ignored).
The physical model must win on every published metric.
"""

import pytest

from pipeline.rig import Rig
from pipeline.stitching import StitchConfig
from profiling import compare_devices, eval_stitch


@pytest.fixture(scope="module")
def underwater():
    return compare_devices.scene(0.12, (256, 128))  # the rig, its frames and the truth panorama


def test_physical_model_beats_inair_double_sphere(underwater):
    rig, frames, truth = underwater
    cfg = StitchConfig(candidates=24, matching_size=96, pano_width=256, pano_height=128)
    exact, _, _ = eval_stitch.evaluate(rig, frames, *truth, cfg, "cpu", "exact")
    rig_ds = Rig([eval_stitch.fit_ds_in_air(c)[0] for c in rig.cameras])
    ds, _, _ = eval_stitch.evaluate(rig_ds, frames, *truth, cfg, "cpu", "inair_ds")
    assert exact["coverage"] > 0.6
    for key in ("inv_mae", "inv_rmse", "bad_0.1", "bad_0.4"):
        assert exact[key] < ds[key], (key, exact[key], ds[key])
    for key in ("psnr", "ssim"):
        assert exact[key] > ds[key], (key, exact[key], ds[key])
    # And the exact model is accurate in absolute terms on this small setting.
    assert exact["inv_mae"] < 0.12 and exact["psnr"] > 25.0, exact


def test_cpu_and_cuda_agree(underwater):
    import warp as wp

    if not wp.is_cuda_available():
        pytest.skip("needs a CUDA device")
    rig, frames, truth = underwater
    # The same kernels and cost storage on both devices (left unset, CUDA would sample float16 images through its
    # textures and store the matching volume in sqrt8x4).
    cfg = StitchConfig(candidates=24, matching_size=96, pano_width=256, pano_height=128, image_precision="single",
                       sampler="kernel", matching_order="candidates", cost_precision="fixed16x4")
    _, cpu, _ = eval_stitch.evaluate(rig, frames, *truth, cfg, "cpu", "cpu")
    _, gpu, _ = eval_stitch.evaluate(rig, frames, *truth, cfg, "cuda:0", "cuda")
    agree = compare_devices.agreement(cpu, gpu)
    assert agree["both"] > 0.5
    assert agree["within_0.001"] > 0.99
    assert agree["rgb_within_1"] > 0.99


# The texture path's agreement with the CPU, by the matching volume's storage: (share of cells within 1 % and
# within 5 % of the CPU's inverse distance, the largest relative change of the inverse-distance MAE and of
# bad_0.1). Measured on an H200 (profiling/results/2026-12-24-h200-codes): fixed16x4 96.4 %, 98.2 %, -0.54 %,
# -0.96 %; sqrt8x4 (CUDA's default) 91.6 %, 96.5 %, -1.3 %, -2.4 %, the texture path the more accurate each time.
# sqrt8's step grows with the cost (about sqrt(c) / 8), so the same moved samples move more codes.
TEXTURE_AGREEMENT = {"fixed16x4": (0.95, 0.97, 0.01, 0.02), "sqrt8x4": (0.89, 0.95, 0.02, 0.035)}


@pytest.mark.parametrize("cost_precision", sorted(TEXTURE_AGREEMENT))
def test_cuda_texture_path_prepares_no_image_array_and_keeps_the_panorama(underwater, cost_precision):
    """CUDA's default kernels (float16 texels through the texture units, one thread per cell) prepare the
    frames straight into the textures, with no image array, and sample them for the guides, the matching and
    the blend: the panorama of the CPU's texture path (Warp's software filter of the same float16 texels, which
    tests/pipeline/test_stitching.py holds to the float32 kernel sampler), as accurate against the truth, with
    the matching volume in CUDA's default storage (sqrt8x4) and in fixed16x4.
    The texture units weigh the four texels in steps of 1/256: a sample moves by up to 1/256 of the colour
    step between texels, enough to move the sub-candidate fit of weakly textured cells by more than 0.1 %
    (half of the cells; the float32 kernel sampler agrees with the CPU to 0.1 % on 99 %: test_cpu_and_cuda_agree)
    and to turn the winner of a few percent of them (TEXTURE_AGREEMENT)."""
    import warp as wp

    if not wp.is_cuda_available():
        pytest.skip("needs a CUDA device")
    rig, frames, truth = underwater
    within_1, within_5, mae_change, bad_change = TEXTURE_AGREEMENT[cost_precision]
    cfg = StitchConfig(candidates=24, matching_size=96, pano_width=256, pano_height=128,
                       cost_precision=cost_precision)
    m_gpu, gpu, st_gpu = eval_stitch.evaluate(rig, frames, *truth, cfg, "cuda:0", "cuda")
    m_cpu, cpu, st_cpu = eval_stitch.evaluate(rig, frames, *truth, st_gpu.config, "cpu", "cpu")
    assert st_gpu.config.sampler == "texture" and st_gpu.images is None and st_gpu.sampled is not None
    assert st_cpu.images is not None and st_cpu.sampled is not st_cpu.images
    agree = compare_devices.agreement(cpu, gpu)
    assert agree["both"] > 0.5 and agree["only_one"] < 0.005, agree
    assert agree["rel_median"] < 2e-3 and agree["within_0.01"] > within_1 and agree["within_0.05"] > within_5, agree
    # As accurate: the inverse distance's MAE and bad_0.1 within the bounds of TEXTURE_AGREEMENT either way, the
    # colours to 0.05 dB of PSNR.
    figures = (m_gpu["inv_mae"], m_cpu["inv_mae"], m_gpu["bad_0.1"], m_cpu["bad_0.1"])
    assert abs(m_gpu["inv_mae"] - m_cpu["inv_mae"]) < mae_change * m_cpu["inv_mae"], figures
    assert abs(m_gpu["bad_0.1"] - m_cpu["bad_0.1"]) < bad_change * m_cpu["bad_0.1"], figures
    assert abs(m_gpu["psnr"] - m_cpu["psnr"]) < 0.05 and abs(m_gpu["ssim"] - m_cpu["ssim"]) < 1e-3
    assert agree["rgb_within_1"] > 0.99 and agree["rgb_within_3"] > 0.999, agree
