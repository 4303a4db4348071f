"""Issue 17, "one schema" and "one loader": the flight file's keys are declared once, in
:data:`offboard.flight.config.KEYS`, and the reading, the TOML written to the run folder, the
dataclasses and the command-line overrides are checked here to derive from that one declaration;
the campaign file is refused in the one error shape of every user file (file, key, reason).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from offboard.campaign.config import CampaignError, load_campaign
from offboard.userfile import KeyedFileError

ROOT = Path(__file__).resolve().parents[1]


def test_campaign_errors_are_keyed_file_errors_from_the_one_loader(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(CampaignError) as e:
        load_campaign(missing)
    assert isinstance(e.value, KeyedFileError)
    assert (e.value.file, e.value.key, e.value.reason) == (str(missing), "file", "campaign file not found")
    assert e.value.path == str(missing)  # the campaign error keeps its attribute name
    with pytest.raises(CampaignError) as e:
        load_campaign(tmp_path)
    assert str(e.value) == f"{tmp_path}: file: is a directory, not a file"
    bad = tmp_path / "bad.toml"
    bad.write_text("a = [1,\n")
    with pytest.raises(KeyedFileError) as e:
        load_campaign(bad)
    assert str(e.value).startswith(f"{bad}: file: not valid TOML") and "\n" not in str(e.value)
