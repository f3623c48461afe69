"""results: the metrics of a run's monitor columns and the learning-curve figure."""

import numpy as np
import pytest
from matplotlib.backends.backend_agg import FigureCanvasAgg

from sb3_safety_layer.results import (
    cumulative_cost,
    cumulative_violations,
    final_return,
    plot_learning_curves,
    save_figure,
    violating_episodes,
)


def episodes(returns, lengths, costs):
    """Monitor columns of a run whose episodes go on after a violation (cost = violating steps)."""
    costs = np.asarray(costs, dtype=float)
    return {
        "r": np.asarray(returns, float),
        "l": np.asarray(lengths, float),
        "t": np.arange(len(returns), dtype=float),
        "episode_cost": costs,
        "episode_violations": costs,
    }


def test_the_two_counts_and_the_final_return():
    run = episodes([1, 2, 3], [10, 20, 30], [0, 5, 2])
    np.testing.assert_array_equal(cumulative_violations(run), [0, 1, 2])  # episodes with a violation
    assert violating_episodes(run) == 2
    steps, cost = cumulative_cost(run)  # over-limit steps, at each episode's end
    np.testing.assert_array_equal(steps, [10, 30, 60])
    np.testing.assert_array_equal(cost, [0, 5, 7])
    assert final_return(np.arange(20.0)) == np.mean(np.arange(10.0, 20.0))
    assert np.isnan(final_return(np.array([])))


def test_curves_against_timesteps_average_runs_of_other_episode_lengths(tmp_path):
    short = episodes([1, 1, 1, 1], [25, 25, 25, 25], [1, 1, 1, 1])  # 1 cost per 25 steps
    long = episodes([3, 3], [50, 50], [0, 0])
    empty = episodes([], [], [])  # no finished episode yet: left out, not a crash
    figure = plot_learning_curves("x", {"a": [short, long, empty], "none": [empty]}, against="timesteps")
    left, right = figure.axes
    (line,) = right.get_lines()  # one method drawn: "none" had no episode
    x, mean = line.get_data()
    assert x[0] == 50 and x[-1] == 100  # the steps both runs reached
    np.testing.assert_allclose(mean, (x / 25) / 2)  # the mean of the short run's cost and the long run's 0
    np.testing.assert_allclose(left.get_lines()[0].get_ydata(), 2.0)
    assert right.get_ylabel() == "over-limit steps (log scale above 10)" and right.get_yscale() == "symlog"
    assert save_figure(lambda: figure, tmp_path / "f.png").stat().st_size > 1000
    with pytest.raises(ValueError, match="against"):
        plot_learning_curves("x", {"a": [short]}, against="seconds")


@pytest.mark.parametrize("against", ["episode", "timesteps"])
def test_titles_fit_with_a_long_env_id(against):
    run = episodes([1, 2, 3], [10, 20, 30], [0, 5, 2])
    label = "SAC on SB3SafeHalfCheetahVelocity-v0"  # plot-zoo's title; the velocity figure's is the env id
    figure = plot_learning_curves(label, {"SAC layer (10 runs)": [run, run]}, against=against)
    renderer = FigureCanvasAgg(figure).get_renderer()
    figure.draw(renderer)
    assert figure.get_suptitle() == label
    for axis in figure.axes:  # each panel's title lies within its panel (it was cut at the figure's middle before)
        title, panel = axis.title.get_window_extent(renderer), axis.get_window_extent(renderer)
        assert label not in axis.get_title() and panel.x0 <= title.x0 and title.x1 <= panel.x1
