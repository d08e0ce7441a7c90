"""Active pose selection against random aimed poses for a camera setup:
the paper arm and object held static (``[motion] model = "static"``),
stereo or pixel cameras.

    python -m benchmarks.active_cameras [--seeds 3] [--candidates 300] [--targets 30 60]
        [--pixel-cameras 0|1|2]

Per seed: the random baseline is the scenario's schedule (each frame a
random configuration aimed so the rig sees the whole object); the active
run starts a fresh ``oc.Calibrator`` on the baseline's first frames up to
the first fit (a camera suggestion needs the object's pose estimate),
then at every frame measures the configuration ``Calibrator.suggest(pool,
k=1)`` picks from one pool of ``--candidates`` aimed configurations, with
the simulator's noise. The criterion is the Cramér-Rao trace of the
parameters the baseline's calibrator estimates, at the truth (the object
pose a nuisance), each normalised by its prior 1-sigma; for each target N
the figure is the number of active frames (those first frames included)
that reaches the trace the random frames reach at N.
"""

from __future__ import annotations

import argparse

import numpy as np

import onlinecal as oc
from onlinecal.estimators.batch import BatchProblem, crlb_history
from onlinecal.model.config import Scenario
from onlinecal_sim.scenario import build_world
from onlinecal_sim.stream import aimed, noise_free_images, stream
from onlinecal_sim.study import true_motion_point, truth_for


def traces(world, frames, truth, names, prior, counts) -> np.ndarray:
    """(len(counts),) ``sum (crlb_i / prior_i)^2`` over ``names`` after each
    count of frames (inf while they do not determine them)."""
    hist = crlb_history(BatchProblem(world.setup, frames), true_motion_point(world),
                        truth.errors, counts)
    sd = np.array([hist[n] if hist[n] is not None else np.full(len(counts), np.nan)
                   for n in names])
    t = np.sum((sd / prior[:, None]) ** 2, axis=0)
    return np.where(np.isfinite(t), t, np.inf)


def study(seed: int, candidates: int, targets, pixel_cameras: int) -> dict:
    s = Scenario(motion_model="static", samples=max(targets), seed=seed,
                 pixel_cameras=pixel_cameras)
    world = build_world(s)
    random_frames = list(stream(world))
    cal = oc.Calibrator(world.setup)
    for f in random_frames:
        cal.step(f)
    est = cal.latest()
    names = [n for n, v in est.link_std.items() if v is not None]
    truth = truth_for(world, [n for n in cal.params.names if n not in names])
    prior = dict(zip(cal.params.names, cal.params.prior_std(cal.cfg)))
    prior = np.array([prior[n] for n in names])
    goal = dict(zip(targets, traces(world, random_frames, truth, names, prior, targets)))
    rng = np.random.default_rng((seed, 1))
    pool = np.array([aimed(world, 0.0, rng) for _ in range(candidates)])
    act = oc.Calibrator(world.setup)
    frames = []
    while act.motion_point() is None:       # the baseline's frames up to the first fit
        frames.append(random_frames[len(frames)])
        act.step(frames[-1])
    sigma = world.setup.rig.image_sigma
    while len(frames) < max(targets):
        q = pool[act.suggest(pool, k=1).indices[0]]
        t = len(frames) * s.sample_interval
        uv = noise_free_images(world, t, q)
        uv = uv + sigma * rng.standard_normal(uv.shape)
        f = oc.Sample(t, q, pixels=uv) if pixel_cameras else oc.Sample(t, q, uv[0], uv[1])
        act.step(f)
        frames.append(f)
    trace = traces(world, frames, truth, names, prior, list(range(1, len(frames) + 1)))
    reached = {N: next((j + 1 for j, v in enumerate(trace) if v <= goal[N]), None)
               for N in targets}
    return {"seed": seed, "reached": reached, "k": len(names)}


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--candidates", type=int, default=300)
    ap.add_argument("--targets", type=int, nargs="+", default=[30, 60])
    ap.add_argument("--pixel-cameras", type=int, default=0, choices=(0, 1, 2))
    a = ap.parse_args(argv)
    rows = [study(s, a.candidates, a.targets, a.pixel_cameras) for s in range(a.seeds)]
    rig = f"{a.pixel_cameras} pixel camera(s)" if a.pixel_cameras else "stereo"
    print(f"paper arm, static object, {rig}, {rows[0]['k']} estimated parameters, "
          f"{a.candidates} aimed candidates, {a.seeds} seeds")
    for N in a.targets:
        got = [r["reached"][N] for r in rows]
        done = [g for g in got if g is not None]
        ratio = f"median {np.median(done):.0f}, {N / np.median(done):.2f}x fewer" \
            if len(done) == len(got) else "not reached by every seed"
        print(f"  random N={N:3d}: active frames to the same trace "
              f"{', '.join('-' if g is None else str(g) for g in got)} ({ratio})")


if __name__ == "__main__":
    main()
