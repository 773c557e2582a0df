"""``gazeloop next-view --mock``: which head poses to look from next, ranked by the predicted volume.

    gazeloop next-view --mock [--seed N] [--noise-free] [--grid-deg STEP] [--span-deg SPAN]
                       [--move both|each]

The mock rig's current estimate is built as its simulator starts a run: the
``[sim]`` scene at t = 0 (``sim_backends.scene``), both heads looking at the
target (``look_at_angles``), each view's frames rendered, flipped with the
seeded pixel noise (none with ``--noise-free``) and run through the CPV emulator
until its self-window has settled; then ``estimate_covariance`` with the mock's
noise model.  The candidates are a pan x tilt grid ``+-SPAN`` around each head's
pose in steps of ``STEP`` (deg, inside the axis limits): ``--move both`` pairs every
pose of one head with every pose of the other, ``--move each`` moves one head at
a time while the other stays; both heads always take a frame.  Printed: the best
candidates, the worst, their volume ratio, and where staying put ranks.

Exit status: 0 a ranking was printed; 1 no candidate sees the target.

The arguments are defined in ``next_view_arguments``, which loads none of the estimator.
"""

from __future__ import annotations

import argparse
import math
from typing import NamedTuple

from drivers.errors import ConfigurationError
from drivers.geometry import Pose, camera_pose, look_at_angles, relative_pose
from runtime.config import RigConfig, mock_rig
from runtime.tracking.next_view import TargetState, Viewpoint, grid_viewpoints, rank_next_views, target_state
from runtime.tracking.next_view_arguments import add_next_view_parser
from runtime.tracking.uncertainty import (
    EstimateCovariance,
    PixelNoise,
    ellipsoid_volume,
    estimate_covariance,
    moment_covariance,
)

__all__ = ["MockEstimate", "add_next_view_parser", "mock_estimate", "run_next_view"]

EXIT_OK, EXIT_NO_CANDIDATE = 0, 1
# Most candidate poses ranked: 10^6 take about a minute (~70 us each); the default grid is 14641.
MAX_CANDIDATES = 1_000_000
# Frames each chip runs before the one estimated from: the first is a full-frame acquisition,
# whose stray flipped pixels leave the self-window within two or three frames.
SETTLE_FRAMES = 5
# How many of the best candidates are listed.
LISTED = 5


class MockEstimate(NamedTuple):
    """The mock rig's estimate at the start of a run."""

    state: TargetState
    covariance: EstimateCovariance
    viewpoints: tuple[Viewpoint, Viewpoint]  # where the heads are
    truth: tuple[float, float, float]  # the target's true centre, rig frame, m


def mock_estimate(rig: RigConfig, seed: int, *, noise_free: bool = False) -> MockEstimate:
    """The estimate and its covariance from the rig's simulated frames at t = 0 (module docstring).

    ``ValueError`` when the estimator has no solution or no covariance for them.
    """
    # The simulator (and the chip's compiled kernels) loads only when a mock estimate is asked
    # for: every other gazeloop command starts without it.
    from drivers.cpv_emulator import CpvEmulator
    from sim_backends.noise import BoardNoise
    from sim_backends.render import FrameRenderer
    from sim_backends.scene import Scene
    from sim_backends.settings import NoiseSettings

    sim = rig.sim
    board = sim.board
    centre, shape = Scene(sim, seed).target_shape(0.0)
    flip_prob = 0.0 if noise_free else sim.noise.pixel_flip_prob
    model = PixelNoise.from_flip_prob(sim.noise.pixel_flip_prob)
    viewpoints, moments, covs = [], [], []
    for index, view in enumerate(rig.view):
        intr = view.camera.intrinsics()
        mount = view.mount.mount()
        pan, tilt = look_at_angles(mount, centre)
        camera = camera_pose(mount, pan, tilt)
        viewpoints.append(Viewpoint(index, pan, tilt, camera))
        renderer = FrameRenderer(intr, board.target_level, board.background_level)
        pixels = intr.width * intr.height
        noise = BoardNoise(NoiseSettings(pixel_flip_prob=flip_prob), board, seed, view.name, pixels=pixels)
        chip = CpvEmulator(intr.width, intr.height, board.threshold, board.dilation_px)
        for _ in range(SETTLE_FRAMES + 1):
            image = renderer.render(camera, [(centre, shape)])
            noise.flip_pixels(image)
            features = chip.process(image)
        moments.append(features.moments)
        covs.append(
            moment_covariance(
                features.moments, model, dilation_px=board.dilation_px, width=intr.width, height=intr.height
            )
        )
    cam1: Pose = viewpoints[0].camera
    baseline = relative_pose(cam1, viewpoints[1].camera)
    k_inv = [v.camera.intrinsics().inverse_matrix() for v in rig.view]
    result = estimate_covariance(*moments, *covs, *k_inv, baseline.rotation, baseline.translation, cam1)
    if result is None:
        raise ValueError("the mock's frames give no estimate (or no covariance)")
    truth = (float(centre[0]), float(centre[1]), float(centre[2]))
    return MockEstimate(target_state(result, cam1), result, (viewpoints[0], viewpoints[1]), truth)


def _angles(vp: Viewpoint) -> str:
    return f"{math.degrees(vp.pan):+6.1f} {math.degrees(vp.tilt):+6.1f}"


def run_next_view(args: argparse.Namespace) -> int:
    """Run ``gazeloop next-view`` with the parsed ``args``; print the ranking; return the exit status."""
    step, span = math.radians(args.grid_deg), math.radians(args.span_deg)
    per_head = (2 * math.floor(span / step + 1e-9) + 1) ** 2
    count = per_head**2 if args.move == "both" else 2 * per_head
    if count > MAX_CANDIDATES:
        raise ConfigurationError(
            f"--grid-deg {args.grid_deg:g} over --span-deg {args.span_deg:g} (--move {args.move}) gives"
            f" {count:.3g} candidate poses, more than {MAX_CANDIDATES}: use a coarser grid or a smaller span"
        )
    rig = mock_rig()
    now = mock_estimate(rig, args.seed, noise_free=args.noise_free)
    grids = []
    for index, view in enumerate(rig.view):
        vp = now.viewpoints[index]
        limits = ((view.pan.min_rad, view.pan.max_rad), (view.tilt.min_rad, view.tilt.max_rad))
        grids.append(grid_viewpoints(index, view.mount.mount(), (vp.pan, vp.tilt), span, step, limits))
    stay = now.viewpoints
    if args.move == "both":
        candidates = [(a, b) for a in grids[0] for b in grids[1]]
    else:
        candidates = [(a, stay[1]) for a in grids[0]] + [(stay[0], b) for b in grids[1]]
    candidates.append(stay)  # staying put, for reference (ranked as any other)
    intrinsics = [v.camera.intrinsics() for v in rig.view]
    noise = PixelNoise.from_flip_prob(rig.sim.noise.pixel_flip_prob)
    ranked = rank_next_views(now.state, candidates, intrinsics, noise, rig.sim.board.dilation_px)
    mm3 = 1e9
    frames = "noise-free" if args.noise_free else f"seed {args.seed}"
    p = now.state.position * 1e3
    print(f"next-view: mock rig, frames {frames}; target at ({p[0]:.1f}, {p[1]:.1f}, {p[2]:.1f}) mm")
    current = ellipsoid_volume(now.state.covariance[:3, :3])
    print(f"current 3-sigma position volume {current * mm3:.4g} mm^3 (before the next frames)")
    print(
        f"candidates seeing the target: {len(ranked)} of {len(candidates)}"
        f" (grid +-{args.span_deg:g} deg, step {args.grid_deg:g} deg, move {args.move})"
    )
    if not ranked:
        print("no candidate keeps the target inside both images")
        return EXIT_NO_CANDIDATE
    names = [v.name for v in rig.view]
    print(f"  rank  {names[0]:>13}  {names[1]:>13}   volume mm^3   (pan tilt, deg)")
    listed = list(enumerate(ranked[:LISTED], start=1))
    if len(ranked) > LISTED:
        listed.append((len(ranked), ranked[-1]))
    for rank, cand in listed:
        by_view = {vp.view: vp for vp in cand.viewpoints}
        label = "worst" if rank == len(ranked) and rank > 1 else f"{rank:5d}"
        print(f"  {label}  {_angles(by_view[0])}  {_angles(by_view[1])}   {cand.volume * mm3:.4g}")
    print(f"volume ratio worst / best: {ranked[-1].volume / ranked[0].volume:.3f}")
    # The last candidate built is staying put; find it by identity (Viewpoints hold arrays).
    for rank, cand in enumerate(ranked, start=1):
        if all(a is b for a, b in zip(cand.viewpoints, stay, strict=True)):
            print(f"staying put: rank {rank}, volume {cand.volume * mm3:.4g} mm^3")
            break
    else:
        print("staying put: the target would not stay inside both images")
    return EXIT_OK
