import pytest

from controller.params import load_paper_scenario


@pytest.fixture(scope="session")
def paper():
    """The canonical paper scenario."""
    return load_paper_scenario()


@pytest.fixture(scope="session")
def rig():
    """The rig scenario (controller/scenarios/rig.toml): rig sensors, a lagging spool, the
    valve-aware law."""
    from controller.params import load_scenario, paper_scenario_path

    return load_scenario(paper_scenario_path().with_name("rig.toml"))


def pytest_collection_modifyitems(config, items):
    """The quick tier is ``pytest -m "not slow"``: whatever runs two processes over the hub
    or needs vcan0 is slow as well as what is marked so."""
    for item in items:
        if item.get_closest_marker("crossprocess") or item.get_closest_marker("vcan"):
            item.add_marker(pytest.mark.slow)
