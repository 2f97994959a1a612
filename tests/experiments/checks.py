"""Checks every quick-study result must pass, shared by the study tests."""


def assert_quick_result(result: dict) -> None:
    """A quick run's JSON: both conventions scored on some agents with sane figures, the nuScenes
    minADE (best mode per agent) never above the Argoverse one, and constant velocity scored on
    exactly the same agents."""
    assert result["quick"] is True
    for convention in ("argoverse", "nuscenes"):
        metrics = result["metrics"][convention]
        assert metrics["num_agents"] > 0 and 0 < metrics["min_ade"] < 100
        assert result["constant_velocity"][convention]["num_agents"] == metrics["num_agents"]
    assert result["metrics"]["nuscenes"]["min_ade"] <= result["metrics"]["argoverse"]["min_ade"] + 1e-6
    assert result["curve"]["points"] and result["wall_seconds"] > 0 and result["code"]["torch"]
