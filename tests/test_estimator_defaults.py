"""Which estimator the programs run unless told otherwise."""

from __future__ import annotations

from sectormap.firmware_iface.base import RadioConfig


def test_the_fusion_the_survey_and_the_stream_bench_run_the_robust_live_estimator():
    from sectormap.tools.cli import build_parser
    from sectormap.tools.session.config import SessionConfig
    from sectormap.tools.session.estimators import DEFAULT_FUSION_ESTIMATOR, make_estimator
    from sectormap.tools.session.pipeline import session_estimator
    parser = build_parser()
    assert parser.parse_args(["fusion"]).estimator == "live-robust"
    bench = parser.parse_args(["bench", "stream"])
    assert (bench.estimator, bench.baseline) == ("live-robust", "live")
    est = make_estimator(DEFAULT_FUSION_ESTIMATOR)
    assert (est.name, est.method) == ("live-robust", "robust")
    survey = session_estimator(SessionConfig().method, RadioConfig(), {})
    assert (survey.name, survey.method) == ("live-robust", "robust")
    # the paper's method stays available
    assert parser.parse_args(["fusion", "--estimator", "live"]).estimator == "live"
    assert make_estimator("live").method == "paper"
