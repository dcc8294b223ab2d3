"""`totalcapture benchmark`'s bookkeeping: its defaults, the mean ± std across seeds, the table."""

from __future__ import annotations

import argparse
import math

from totalcapture.pipeline.report.benchmark_suite import (
    DEV_SEEDS,
    TEST_SEEDS,
    aggregate,
    format_suite_table,
    register,
)


def test_defaults_run_the_whole_pipeline_on_the_dev_seeds():
    """The issue's targets are on the last fit: the suite runs to flow_3 and the joints' uncertainty on it unless
    told otherwise."""
    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    args = parser.parse_args(["benchmark", "OUT"])
    assert args.until == "joint_uncertainty" and args.split == "dev" and args.noise == "legacy,realistic"
    assert not set(DEV_SEEDS) & set(TEST_SEEDS)


def test_aggregate_is_mean_and_std_over_seeds_and_counts_finite_values():
    runs = {
        "realistic": {
            201: {"stages": {"flow_3": {"body_mm": 10.0, "face_mm": 4.0, "fit_vs_true_iou": 0.9, "cover95_body": 0.9}}},
            202: {"stages": {"flow_3": {"body_mm": 20.0, "face_mm": 6.0, "fit_vs_true_iou": float("nan")}}},
            203: {"stages": {"flow_3": {"body_mm": 30.0, "face_mm": 8.0, "fit_vs_true_iou": 0.95}}},
            204: {"stages": {"gt": {"body_mm": 0.0}}},
        }
    }
    row = aggregate(runs)["realistic"]["flow_3"]
    assert row["face_mm"] == {"mean": 6.0, "std": math.sqrt(8 / 3), "n": 3}
    assert math.isclose(row["fit_vs_true_iou"]["mean"], 0.925) and row["fit_vs_true_iou"]["n"] == 2
    table = format_suite_table(aggregate(runs)).splitlines()
    assert len(table) == 3  # header, rule, flow_3: the ground truth's own row is left out
    assert table[2].startswith("| realistic | flow_3 | 20.0 ± 8.2 | - | 6.0 ± 1.6 |")  # no hands error: "-"
    assert "0.925 ± 0.025" in table[2]
    assert table[2].endswith("| 0.900 ± 0.000 | - | - |")  # the joints' 95 % intervals: the share holding the truth
