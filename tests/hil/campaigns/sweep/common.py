"""Campaign texts and loaders shared by the tests of :mod:`hil.campaigns.sweep`."""

from __future__ import annotations

import tomllib
from pathlib import Path

from hil.campaigns.sweep.campaign import Campaign
from hil.campaigns.sweep.parsing import load_campaign, parse_campaign

REPO = Path(__file__).resolve().parents[4]

# 2 x 2 grid x 5 runs = 20 runs of 1.5 s. The zero-force runs start within 0.05 rad of
# upright on the nominal plant, which the designed LQR gains settle (rig comment: 0.05 rad
# settles to < 0.01 rad in ~0.7 s): all stable. 3 N for 50 ms at the pole tip is an
# impulse of 0.15 N s, three times the 0.05 N s that already drops the preset pendulum:
# none stable.
CAMPAIGN_20 = """
[campaign]
name = "t20"
seed = 7
runs = 5
batch_size = 2

[base]
rig = "single"
controller = "pidnnc"
eta_mode = "fixed"
duration_s = 1.5
initial_angle_rad = 0.05

[disturbance]
t_start_s = 0.4
width_s = 0.05
force_N = 0.0
target = "pole"

[[parameter]]
name = "controller.eta"
values = [0.0, 30.0]

[[parameter]]
name = "disturbance.force_N"
values = [0.0, 3.0]

[[parameter]]
name = "initial_angle_rad"
distribution = "uniform"
low = -0.05
high = 0.05
"""


def campaign_from_file(tmp_path: Path, text: str, name: str = "c.toml") -> Campaign:
    """Write ``text`` to ``tmp_path/name`` and load it."""
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return load_campaign(path)


def parse_text(text: str) -> Campaign:
    """Parse a campaign text (relative rig paths are not resolved)."""
    return parse_campaign(tomllib.loads(text), "test.toml")


BASE = """
[campaign]
seed = 11
{campaign}
[base]
rig = "single"
duration_s = 1.0
"""


def random_campaign(params: str, runs: int = 10, extra: str = "") -> Campaign:
    """:data:`BASE` with ``runs`` runs, ``extra`` tables and ``params``."""
    return parse_text(BASE.format(campaign=f"runs = {runs}") + extra + params)
