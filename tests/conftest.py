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
