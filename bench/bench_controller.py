"""Benchmark of the controller core (not a test: prints per-sample compute times).

* ``controller_step`` for one episode (N = 1) called from Python, as the ``cbm`` node does
  through :class:`ebike_abs_controller.controller.Controller`, per controller kind;
* ``controller_step`` per episode and sample inside one jitted loop over N = 50 episodes, as the
  batch runner calls it, for estimator windows of 5 and 21 samples.

The wheel-speed input is an ABS-like trace (25 km/h, decelerating with an 8 Hz oscillation of
+-17.7 m/s^2 at the rim), so the CBM does switch. Cross-process latency is not measured here.

Run: ``make bench`` or ``python bench/bench_controller.py`` in a sourced workspace.
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np

from ebike_abs_controller.acceleration_estimator import EstimatorParams
from ebike_abs_controller.controller import (
    Controller,
    controller_step,
    initial_controller_state,
    load_controller_settings,
)
from ebike_abs_controller.jit import njit
from ebike_abs_controller.wheel_sample import WHEEL_SAMPLE_DTYPE, empty_samples, wheel_sample

PERIOD_S = 1e-3
SAMPLES = 2000
EPISODES = 50
REPEATS = 5


def wheel_trace(samples: int, phase_rad: float = 0.0) -> np.ndarray:
    """Wheel speed [rad/s] every ms: 19.75 rad/s, -5 rad/s^2, +-50 rad/s^2 at 8 Hz."""
    t = np.arange(samples) * PERIOD_S
    w = 2.0 * math.pi * 8.0
    return 19.75 - 5.0 * t + 1.0 * np.sin(w * t + phase_rad)


@njit
def batch_loop(times, front, rear, slips, params, state):
    """The batch runner's pattern: samples outer, episodes inner, one jitted loop."""
    for k in range(times.size):
        for i in range(front.shape[0]):
            controller_step(i, state, times[k], front[i, k], rear[i], slips[k], params)


def best_of(repeats: int, function) -> float:
    """Smallest wall time of ``repeats`` calls of ``function`` [s]."""
    best = math.inf
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        best = min(best, time.perf_counter() - started)
    return best


def bench_single() -> None:
    """Per-sample time of Controller.step (N = 1, called from Python) per kind."""
    times = np.arange(SAMPLES) * PERIOD_S
    omega = wheel_trace(SAMPLES)
    slips = -0.05 - 0.1 * np.sin(2.0 * math.pi * 8.0 * times)
    print(f'controller_step, N = 1, called from Python ({SAMPLES} samples, best of {REPEATS}):')
    for kind in ('none', 'cbm', 'bangbang', 'oracle'):
        controller = Controller(load_controller_settings(surface='wet').controller_params(kind))
        controller.step(0.0, wheel_sample(0.0, valid=False))  # compile

        def run(controller=controller):
            controller.reset()
            for t, w, s in zip(times, omega, slips, strict=True):
                controller.step(t, wheel_sample(w), true_slip=s)

        per_sample_us = best_of(REPEATS, run) / SAMPLES * 1e6
        print(
            f'  {kind:9s} {per_sample_us:6.2f} us/sample   '
            f'(releases in the run: {controller.release_count})'
        )


def bench_batch() -> None:
    """Per-episode, per-sample time of controller_step inside a jitted loop over N episodes."""
    times = np.arange(SAMPLES) * PERIOD_S
    omega = np.array([wheel_trace(SAMPLES, phase) for phase in np.linspace(0, 6, EPISODES)])
    slips = np.full(SAMPLES, -0.05)
    front = np.zeros(omega.shape, dtype=WHEEL_SAMPLE_DTYPE)
    front['speed_radps'], front['valid'], front['present'] = omega, True, True
    rear = empty_samples(EPISODES)
    base = load_controller_settings(mode='thesis', surface='wet').controller_params('cbm')
    print(
        f'controller_step inside one jitted loop over N = {EPISODES} episodes '
        f'({SAMPLES} samples, best of {REPEATS}):'
    )
    bike = load_controller_settings().controller_params('cbm')
    variants = [
        (
            f'cbm (thesis), window {window:2d}',
            dataclasses.replace(base, estimator=EstimatorParams(window)),
        )
        for window in (5, 21)
    ] + [('bike pipeline, auto      ', bike)]
    for label, variant in variants:
        params = variant.as_array().reshape(1)[0]
        state = initial_controller_state(EPISODES)
        batch_loop(times[:2], front[:, :2], rear, slips[:2], params, state)  # compile

        def run(params=params, state=state):
            state[:] = initial_controller_state(EPISODES)
            batch_loop(times, front, rear, slips, params, state)

        total_s = best_of(REPEATS, run)
        per_sample_ns = total_s / (SAMPLES * EPISODES) * 1e9
        print(
            f'  {label}: {per_sample_ns:6.0f} ns per episode-sample, '
            f'{total_s / SAMPLES * 1e6:6.1f} us per control period for all {EPISODES} '
            f'(releases per episode: {state["release_count"].mean():.1f})'
        )


if __name__ == '__main__':
    bench_single()
    bench_batch()
