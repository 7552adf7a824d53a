"""The statistics of the evaluation protocol on known cases."""

import numpy as np
import pytest

from hevbook.marl.stats import (episode_summary, interquartile_mean, probability_of_improvement,
                                stratified_bootstrap_ci)


def test_interquartile_mean_of_known_cases():
    assert interquartile_mean(np.arange(1, 9)) == pytest.approx(4.5)  # mean of 3, 4, 5, 6
    assert interquartile_mean([[1, 2, 3, 4], [5, 6, 7, 8]]) == pytest.approx(4.5)  # pooled
    # an outlier in the outer quarters changes nothing
    assert interquartile_mean([1, 2, 3, 4, 5, 6, 7, 1000]) == pytest.approx(4.5)
    assert interquartile_mean([2.0, 4.0]) == pytest.approx(3.0)  # nothing to trim


def test_probability_of_improvement_on_known_cases():
    assert probability_of_improvement([[3, 4, 5]], [[0, 1, 2]]) == 1.0
    assert probability_of_improvement([[0, 1, 2]], [[3, 4, 5]]) == 0.0
    assert probability_of_improvement([[1, 2, 3]], [[1, 2, 3]]) == pytest.approx(0.5)
    # 2 of 4 pairs greater, 1 tie: (2 + 0.5) / 4; averaged with a certain win on a second task
    assert probability_of_improvement([[1, 3], [9]], [[1, 2], [0]]) == pytest.approx(
        (0.625 + 1.0) / 2)


def test_stratified_bootstrap_interval_is_seeded_and_brackets_the_estimate():
    rng = np.random.default_rng(0)
    scores = [rng.normal(10, 2, size=5), rng.normal(3, 1, size=7)]
    est, lo, hi = stratified_bootstrap_ci(scores, n_resamples=500, seed=1)
    assert lo <= est <= hi and hi - lo > 0
    assert stratified_bootstrap_ci(scores, n_resamples=500, seed=1) == (est, lo, hi)
    # more runs per task give a narrower interval
    many = [rng.normal(10, 2, size=200), rng.normal(3, 1, size=280)]
    _, lo2, hi2 = stratified_bootstrap_ci(many, n_resamples=500, seed=1)
    assert hi2 - lo2 < (hi - lo) / 2


def test_bootstrap_resamples_within_each_task():
    # two tasks of constant scores: stratification keeps one run of each task per resample, so
    # the mean of the pooled runs cannot move; an unstratified bootstrap would
    est, lo, hi = stratified_bootstrap_ci([np.zeros(1), np.ones(1)],
                                          statistic=lambda t: np.concatenate(t).mean(),
                                          n_resamples=200)
    assert est == lo == hi == 0.5


def test_interval_coverage_is_about_right():
    rng = np.random.default_rng(3)
    hits = 0
    for trial in range(60):
        data = rng.normal(0.0, 1.0, size=40)
        _, lo, hi = stratified_bootstrap_ci(data, statistic=lambda t: t[0].mean(),
                                            n_resamples=300, seed=trial)
        hits += lo <= 0.0 <= hi
    assert 0.8 <= hits / 60 <= 1.0, hits


def test_episode_summary_counts_timeouts_at_the_limit():
    summary = episode_summary([10, 20, 100, 30], [True, True, False, True], limit=100)
    assert summary["success_rate"] == 0.75
    assert summary["length_mean"] == pytest.approx(40.0)  # (10 + 20 + 100 + 30) / 4
    assert summary["paper_mean"] == pytest.approx(20.0)  # successful episodes only
    assert summary["paper_sd"] == pytest.approx(10.0)
    paper_unit = episode_summary([10, 20], [True, True], limit=100, unit=2)
    assert paper_unit["paper_mean"] == pytest.approx(7.5)
    assert np.isnan(episode_summary([100], [False], limit=100)["paper_mean"])


def test_bad_input_is_refused_with_the_value():
    with pytest.raises(ValueError, match=r"at least one run, got task sizes \[0\]"):
        interquartile_mean([[]])
    with pytest.raises(ValueError, match="not all finite"):
        interquartile_mean([1.0, np.nan])
    with pytest.raises(ValueError, match=r"confidence must be in \(0, 1\), got 1.5"):
        stratified_bootstrap_ci([1.0, 2.0], confidence=1.5)
    with pytest.raises(ValueError, match="x has 1 tasks and y has 2"):
        probability_of_improvement([[1]], [[1], [2]])
    with pytest.raises(ValueError, match=r"must lie in \[0, 100\], got min 5.0 and max 150.0"):
        episode_summary([5, 150], [True, False], limit=100)


def test_curve_band_lines_up_runs_of_different_lengths(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    from hevbook.marl.plots import curve_band, plot_intervals, plot_learning_curves, read_log

    path = tmp_path / "log.csv"
    path.write_text("update,agent_steps,delivered,preset\n1,100,,a\n2,200,0.5,a\n3,300,1.0,b\n")
    log = read_log(str(tmp_path))
    assert np.isnan(log["delivered"][0]) and log["preset"][2] == "b"
    a = {"agent_steps": np.array([0.0, 100.0]), "delivered": np.array([0.0, 1.0])}
    b = {"agent_steps": np.array([0.0, 50.0, 200.0]), "delivered": np.array([0.0, 1.0, 1.0])}
    band = curve_band([a, b], "delivered", points=3)
    np.testing.assert_allclose(band["x"], [0, 50, 100])
    np.testing.assert_allclose(band["iqm"], [0.0, 0.75, 1.0])  # mean of two runs
    assert (band["low"] <= band["iqm"] + 1e-12).all()
    assert (band["iqm"] <= band["high"] + 1e-12).all()
    with pytest.raises(ValueError, match="do not overlap"):
        curve_band([a, {"agent_steps": np.array([150.0, 200.0]),
                        "delivered": np.array([0.0, 1.0])}], "delivered")
    plot_learning_curves({"x": [a, b]})
    plot_intervals({"x": [0.1, 0.2, 0.3]})


def test_evaluation_summaries_give_the_paper_style_length_in_the_papers_unit():
    from hevbook.marl.evaluate import summarize_episodes

    episodes = {"length": [10, 20, 100], "success": [True, True, False], "return": [1, 1, 0],
                "delivered": [1, 1, 0]}
    s = summarize_episodes(episodes, limit=100)
    assert s["paper_mean"] == pytest.approx(15.0)  # decisions, successes only
    # the paper counts physics steps / 10: a decision is 5 physics steps, so half a unit
    assert s["paper_unit_mean"] == pytest.approx(7.5)
    assert s["length_mean"] == pytest.approx(130 / 3)


def test_the_batched_iqm_bootstrap_matches_the_loop_over_resamples():
    rng = np.random.default_rng(3)
    scores = [rng.normal(size=5), rng.normal(size=3) + 2.0]
    fast = stratified_bootstrap_ci(scores, n_resamples=4000, seed=2)
    slow = stratified_bootstrap_ci(scores, statistic=lambda t: interquartile_mean(t),
                                   n_resamples=4000, seed=2)
    assert fast[0] == slow[0]
    # different draws of the same distribution: the ends agree to bootstrap noise
    assert abs(fast[1] - slow[1]) < 0.1 and abs(fast[2] - slow[2]) < 0.1
