"""The paper's simulation results as data: Table I (separation success and pushes, section IV-C)
and Table II (grasp success, section IV-C), 25 tests per n on tightly stacked test objects.

Each row maps n (3..8) to its value. :mod:`policy.evaluation.tables` prints them beside ours.
"""
from __future__ import annotations

OBJECTS = (3, 4, 5, 6, 7, 8)


def _by_n(values) -> dict[int, object]:
    if len(values) != len(OBJECTS):
        raise ValueError(f"a row needs {len(OBJECTS)} values, got {len(values)}")
    return dict(zip(OBJECTS, values))


# Table I, "Success rate of separation (pushing times <= 2 x n) (%)".
TABLE_I_SEPARATION: dict[str, dict[int, float]] = {
    "Non-RL pushing": _by_n((100, 96, 96, 96, 84, 60)),
    "Local-reward RL [16]": _by_n((100, 92, 88, 84, 84, 76)),
    "The proposed method": _by_n((100, 100, 100, 100, 100, 100)),
}

# Table I, "Mean and standard variance of pushing times": (mean, spread) per n. The paper does
# not say which estimator its "standard variance" is (docs/policy.md "The statistics").
TABLE_I_PUSHES: dict[str, dict[int, tuple[float, float]]] = {
    "Non-RL pushing": _by_n(((3.20, 0.71), (4.80, 2.10), (6.88, 2.19), (7.84, 2.13),
                             (10.67, 3.18), (14.40, 3.22))),
    "Local-reward RL [16]": _by_n(((3.88, 1.01), (5.80, 1.71), (7.84, 1.89), (9.32, 2.78),
                                   (11.40, 3.00), (14.32, 3.73))),
    "The proposed method": _by_n(((2.80, 0.71), (3.59, 0.85), (5.72, 1.34), (6.68, 1.28),
                                  (8.21, 1.31), (10.90, 1.53))),
}

# Table II, "Success rate of grasping (%)": the mean over the tests of objects / grasp attempts.
TABLE_II_GRASP: dict[str, dict[int, float]] = {
    "Grasping-only method": _by_n((32.75, 32.26, 34.63, 30.26, 28.59, 25.81)),
    "The proposed method": _by_n((98.68, 97.09, 100.0, 97.40, 98.31, 97.56)),
}
