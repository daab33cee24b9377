"""scripts/plot_learning.py: evaluation curves of benchmark_learning.py runs against baseline returns."""

import runpy
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "plot_learning.py"


@pytest.fixture(scope="module")
def plot():
    return runpy.run_path(str(SCRIPT))  # the script's functions, without running main()


def write_run(folder: Path, steps, seconds, means) -> Path:
    folder.mkdir(parents=True)
    pd.DataFrame({"steps": steps, "seconds": seconds, "mean": means, "std": 0.0}).to_csv(folder / "curve.csv", index=False)
    return folder


def test_read_curve_takes_a_folder_or_its_csv_and_sorts_by_steps(plot, tmp_path):
    run = write_run(tmp_path / "run", [500, 250], [60.0, 30.0], [2.0, 1.0])
    for path in (run, run / "curve.csv"):
        curve = plot["read_curve"](path)
        np.testing.assert_array_equal(curve["steps"], [250, 500])
        np.testing.assert_array_equal(curve["mean"], [1.0, 2.0])


def test_read_curve_errors_name_the_file_and_what_is_wrong(plot, tmp_path):
    with pytest.raises(ValueError, match="no such file"):
        plot["read_curve"](tmp_path / "missing")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(ValueError, match=r"empty.csv: not a readable CSV"):
        plot["read_curve"](tmp_path / "empty.csv")
    (tmp_path / "wrong.csv").write_text("steps,return\n1,2\n")
    with pytest.raises(ValueError, match=r"wrong.csv: missing column\(s\) \['seconds', 'mean'\]"):
        plot["read_curve"](tmp_path / "wrong.csv")
    (tmp_path / "header.csv").write_text("steps,seconds,mean\n")
    with pytest.raises(ValueError, match="no evaluations yet"):
        plot["read_curve"](tmp_path / "header.csv")


def test_parse_baseline(plot):
    assert plot["parse_baseline"]("random policy=252") == ("random policy", 252.0)
    assert plot["parse_baseline"]("a=b=-1.5") == ("a=b", -1.5)
    for bad in ("252", "random=", "=3", "random=many"):
        with pytest.raises(ValueError, match="expected NAME=VALUE"):
            plot["parse_baseline"](bad)


def test_seeds_of_a_label_share_a_colour_and_their_mean_is_drawn(plot, tmp_path):
    a0 = plot["read_curve"](write_run(tmp_path / "a0", [1, 2, 3], [60, 120, 180], [10.0, 20.0, 30.0]))
    a1 = plot["read_curve"](write_run(tmp_path / "a1", [1, 2], [120, 240], [30.0, 40.0]))  # stopped earlier
    b = plot["read_curve"](write_run(tmp_path / "b", [1, 2], [60, 120], [5.0, 6.0]))
    figure = plot["plot_curves"]([("A", a0), ("A", a1), ("B", b)], [("random", 7.0)], x="minutes")
    ax = figure.axes[0]
    assert len(ax.get_lines()) == 5  # two seeds of A, their mean, B, the baseline
    lines = {line.get_label(): line for line in ax.get_lines() if not line.get_label().startswith("_")}
    assert set(lines) == {"A, each seed", "A, mean of 2", "B", "random"}  # the second seed of A is not in the legend
    mean = lines["A, mean of 2"]
    np.testing.assert_allclose(mean.get_xdata(), [1.5, 3.0])  # minutes, averaged over the seeds' first two evaluations
    np.testing.assert_allclose(mean.get_ydata(), [20.0, 30.0])
    assert mean.get_color() == lines["A, each seed"].get_color() != lines["B"].get_color()
    np.testing.assert_allclose(lines["B"].get_xdata(), [1.0, 2.0])
    np.testing.assert_allclose(lines["random"].get_ydata(), [7.0, 7.0])
    assert ax.get_xlabel() == "wall-clock minutes"
    with pytest.raises(ValueError, match="x must be one of"):
        plot["plot_curves"]([("B", b)], x="hours")


def test_main_writes_the_png_and_rejects_bad_input(plot, tmp_path, capsys):
    run = write_run(tmp_path / "run", [1, 2], [1, 2], [1.0, 2.0])
    out = tmp_path / "figures" / "curves.png"
    plot["main"]([str(run), "--baseline", "zero=3", "--out", str(out)])
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit, match="2 labels for 1 runs"):
        plot["main"]([str(run), "--labels", "a", "b", "--out", str(out)])
    with pytest.raises(SystemExit, match="expected NAME=VALUE"):
        plot["main"]([str(run), "--baseline", "zero", "--out", str(out)])
