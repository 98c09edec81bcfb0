"""Fixtures of the campaign tests: small campaign files and one finished campaign directory."""

from __future__ import annotations

from pathlib import Path

import pytest

from hil.campaign.engines import LocalEngine
from hil.campaign.runner import run_campaign
from hil.campaign.spec import load_campaign

SMALL = """
[campaign]
name = "small"
scenario = "paper"
cases = ["case1"]
controllers = ["ARCBF", "PID"]
samples = {samples}
seed = 3
duration_s = {duration}

[parameters]
"truth.sigma0_nm_per_rad" = {{ distribution = "uniform", low = 5.0e5, high = 2.0e6 }}
"arm.mass_kg" = {{ distribution = "uniform", low = 0.8, high = 1.2, relative = true }}
"valve.eps_m" = {{ distribution = "uniform", low = 0.0, high = 1.0e-4 }}
"valve.mode" = ["backlash", "deadzone"]
"""


def write_small(directory: Path, samples: int = 4, duration: float = 0.5, name: str = "small.toml") -> Path:
    path = directory / name
    path.write_text(SMALL.format(samples=samples, duration=duration))
    return path


@pytest.fixture
def quiet():
    lines: list[str] = []
    return lines.append


@pytest.fixture(scope="module")
def small_campaign_dir(tmp_path_factory):
    """A finished campaign of 4 samples x ARCBF, PID (8 runs of 0.5 s) on 2 local workers."""
    root = tmp_path_factory.mktemp("campaign")
    campaign = load_campaign(write_small(root))
    out = root / "out"
    run_campaign(campaign, out, LocalEngine(2), emit=lambda line: None)
    return out, campaign
