"""The sample stream: one :class:`onlinecal.Sample` per sample interval."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

import onlinecal as oc
from onlinecal.model.config import FilterConfig

from .scenario import World, build_world
from .schedule import aim

__all__ = ["aimed", "noise_free_images", "simulate", "stream", "suggested"]


def noise_free_images(world: World, t: float, q) -> np.ndarray:
    """True image points (C, P, 2) at time t and joint angles q (stereo: left, right)."""
    pts = world.object_pose(t)
    pts_base = world.setup.object_points @ pts[:3, :3].T + pts[:3, 3]
    T = world.robot_at(t).fk(q)
    return world.setup.rig.project((pts_base - T[:3, 3]) @ T[:3, :3])


def aimed(world: World, t: float, rng: np.random.Generator) -> np.ndarray:
    """A joint configuration drawn from ``rng`` from which the true arm at
    time t (``World.robot_at``) has its rig see the whole object, inside
    the scenario's schedule (depths, image margin, joint range)."""
    s = world.scenario
    pose = world.object_pose(t)
    pts_base = world.setup.object_points @ pose[:3, :3].T + pose[:3, 3]
    return aim(world.robot_at(t), world.aim_rig, pts_base, rng, depth_min=s.depth_min,
               depth_max=s.depth_max, half_width=0.5 * s.image_width * (1 - s.image_margin),
               joint_range=s.joint_range)


def suggested(world: World, t: float, rng: np.random.Generator, planner: oc.Calibrator):
    """``[scenario] poses = "active"``: ``(pool, suggestion, q)``: the
    ``pose_candidates`` configurations :func:`aimed` at time t, the
    ``planner.suggest`` of them under the scenario's ``pose_criterion``
    (None while the planner cannot plan yet: a camera suggestion needs
    three frames, ``Calibrator.can_suggest``) and the configuration taken,
    its pick, or the first candidate without one or when none is
    feasible."""
    s = world.scenario
    pool = np.array([aimed(world, t, rng) for _ in range(s.pose_candidates)])
    pick = planner.suggest(pool, k=1, criterion=s.pose_criterion) \
        if planner.can_suggest() else None
    return pool, pick, pool[pick.indices[0]] if pick is not None and pick.indices.size \
        else pool[0]


def stream(world: World, samples: int | None = None, seed: int | None = None,
           noise: bool = True, noise_seed: int | None = None,
           planner: oc.Calibrator | None = None, on_pick=None) -> Iterator[oc.Sample]:
    """Yield the scenario's frames; the same seed gives bit-identical samples.

    The joint schedule and the image noise draw from independent streams of
    one seed, so changing the noise level leaves the schedule unchanged;
    ``noise_seed`` draws other noise on the same schedule (Monte Carlo on a
    fixed schedule). ``noise=False`` yields the noise-free images.

    ``planner`` (optional) is a calibrator the stream steps with every
    frame before yielding it, so a caller reads the calibration from it
    instead of stepping the frames again. With ``[scenario] poses =
    "active"`` the loop is closed: each frame's configuration is the one
    ``planner`` (None: a fresh ``oc.Calibrator(world.setup)``) picks
    (:func:`suggested`), and ``on_pick(k, pool, suggestion)`` (optional)
    hears of each before frame k is measured. The candidates draw from the
    schedule's stream; the noise stream is the one of ``"random"``.
    """
    s = world.scenario
    seed = s.seed if seed is None else seed
    schedule_seq, noise_seq = np.random.SeedSequence(seed).spawn(2)
    if noise_seed is not None:
        noise_seq = np.random.SeedSequence([seed, noise_seed, 1])
    schedule_rng, noise_rng = np.random.default_rng(schedule_seq), np.random.default_rng(noise_seq)
    sigma = world.setup.rig.image_sigma
    shape = world.setup.rig.project(world.setup.object_points).shape
    active = s.poses == "active"
    if active and planner is None:
        planner = oc.Calibrator(world.setup)
    for k in range(s.samples if samples is None else samples):
        t = k * s.sample_interval
        if active:
            pool, pick, q = suggested(world, t, schedule_rng, planner)
            if on_pick is not None:
                on_pick(k, pool, pick)
        else:
            q = aimed(world, t, schedule_rng)
        uv = noise_free_images(world, t, q)
        if noise:
            uv = uv + sigma * noise_rng.standard_normal(shape)
        frame = oc.Sample(t, q, pixels=uv) if world.scenario.pixel_cameras else \
            oc.Sample(t, q, uv[0], uv[1])
        if planner is not None:
            planner.step(frame)
        yield frame


def simulate(scenario, samples: int | None = None, seed: int | None = None,
             filter_cfg: FilterConfig | None = None):
    """Run a whole scenario: ``(world, t, q, images)`` arrays, ``images``
    (N, C, P, 2) (``Sample.images``: stereo left and right, or the pixels);
    ``filter_cfg`` configures the planner of active poses."""
    world = build_world(scenario)
    planner = oc.Calibrator(world.setup, filter_cfg) if scenario.poses == "active" else None
    frames = list(stream(world, samples, seed, planner=planner))
    t = np.array([f.t for f in frames])
    q = np.array([f.q for f in frames])
    return world, t, q, np.array([f.images for f in frames])
