"""Duration invariance (the paper's tau-scaled velocity features): a model trained on demonstrations
of one duration, unrolled at 0.8x and 1.25x that duration, still clears the obstacle it clears at 1x
and converges to the goal."""

from __future__ import annotations

import numpy as np

from reactive_dmp.demos.synthetic import DemonstratorConfig, generate_baseline, generate_setting
from reactive_dmp.learning import baseline_primitive, train_from_demonstrations
from reactive_dmp.planning import rollout


def test_trained_model_clears_at_other_durations():
    cfg = DemonstratorConfig(duration_jitter=0.0)  # every demo of one duration
    primitive = baseline_primitive(generate_baseline(seed=0, n_demos=5, config=cfg))
    demos = generate_setting("sphere", 0, seed=0, n_demos=5, config=cfg)  # on the path
    obstacle = demos[0].obstacles[0]
    T = float(np.mean([d.duration for d in demos]))
    art = train_from_demonstrations([], demos, seed=0, primitive=primitive, max_epochs=60, num_threads=1)
    model = art.coupling_model()
    scales = (0.8, 1.0, 1.25)
    ro = rollout(primitive, starts=np.broadcast_to(primitive.start, (3, 3)), durations=[s * T for s in scales],
                 obstacle_points=[obstacle.points()], model=model)
    base = rollout(primitive, durations=T, obstacle_points=[obstacle.points()])
    assert obstacle.signed_distance(base.positions[0]).min() < 0  # uncoupled, it goes through
    for k, s in enumerate(scales):
        path = ro.positions[k, : ro.n_steps[k]]
        assert obstacle.signed_distance(path).min() > 0.0, f"hits at {s}x duration"
        assert np.linalg.norm(path[-1] - primitive.goal) < 0.02, f"misses the goal at {s}x duration"
    # the path's shape is nearly the same at each duration (tau-invariance), not just "some" avoidance
    n = ro.n_steps
    at_half = [ro.positions[k, n[k] // 2] for k in range(3)]
    assert np.linalg.norm(at_half[0] - at_half[1]) < 0.03 and np.linalg.norm(at_half[2] - at_half[1]) < 0.03
