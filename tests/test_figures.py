"""Figures are drawn from evaluation JSON alone."""

from cpo_agent.scale_plots import PANELS, violin_figure


def test_violin_figure_from_an_evaluation_json(tmp_path):
    rows = [{key: float(k) for key, _ in PANELS} for k in range(5)]
    flat = [{key: 1.0 for key, _ in PANELS} for _ in range(5)]  # a constant metric still draws
    payload = {
        "feeder": "123bus",
        "chargers": 500,
        "seed": 1,
        "policies": {"cafap": {"scenarios": rows}, "no_charging": {"scenarios": flat}},
    }
    path = violin_figure(payload, tmp_path / "out" / "metrics_violin.png")
    assert path.exists() and path.stat().st_size > 10_000
