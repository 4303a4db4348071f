"""Tuning files: the shipped one parses to Table 6.1; bad ones give one clear error line."""

import math
from pathlib import Path

import pytest

from offboard.cli import main
from offboard.tuning.config import TuningError, load_tuning, tuning_from_dict

ROOT = Path(__file__).resolve().parents[1]
TUNING = ROOT / "tuning" / "antx.toml"

GOOD = """
airframe = "default"
[roll]
W_S = { dc = 1e-4, freq = 21.0, mag = 1.0, hf = 1.7 }
W_R = { max = 0.06 }
Kp = [1e-3, 1.0]
Ki = [1e-3, 5.0]
Kd = [1e-6, 0.02]
N = 108.76
K_bar = 10.0
[pitch]
W_S = { dc = 1e-4, freq = 21.0, mag = 1.0, hf = 1.7 }
Kp = [1e-3, 1.0]
Ki = [1e-3, 5.0]
Kd = 0
N = 108.76
K_bar = 10.0
[yaw]
W_S = { dc = 1e-4, freq = 13.0, mag = 1.0, hf = 1.5 }
Kp = [1e-3, 1.0]
Ki = [1e-3, 5.0]
Kd = [1e-6, 0.02]
N = 108.76
K_bar = "rule"
"""


def test_shipped_file_is_table_6_1():
    cfg = load_tuning(TUNING)
    assert cfg.axes["roll"].W_S == {"dc": 1e-4, "freq": 21.0, "mag": 1.0, "hf": 1.7}
    assert cfg.axes["pitch"].W_S == {"dc": 1e-4, "freq": 21.0, "mag": 1.0, "hf": 1.7}
    assert cfg.axes["yaw"].W_S == {"dc": 1e-4, "freq": 13.0, "mag": 1.0, "hf": 1.5}
    assert [cfg.axes[a].K_bar for a in ("roll", "pitch", "yaw")] == [10.0, 10.0, 3.0]  # Table 6.3
    assert cfg.starts == 10 and cfg.airframe_path is None


def test_good_variant_parses(tmp_path):
    f = tmp_path / "t.toml"
    f.write_text(GOOD)
    cfg = load_tuning(f)
    assert cfg.axes["pitch"].W_R is None and cfg.axes["pitch"].bounds["Kd"] == (0.0, 0.0)
    assert cfg.axes["yaw"].K_bar == "rule"
    probs = cfg.problems()
    assert set(probs) == {"roll", "pitch", "yaw"}
    assert probs["roll"].free == ("Kp", "Ki", "Kd")


BAD = [
    ("[roll]\nW_S = {", "<file>", "not valid TOML"),
    (GOOD.replace('hf = 1.7 }\nW_R', 'hf = 0.5 }\nW_R', 1), "roll.W_S.hf", "dc < mag < hf"),
    (GOOD.replace("W_R = { max = 0.06 }", "W_R = { max = -1 }"), "roll.W_R.max", "must be > 0"),
    (GOOD.replace("Kp = [1e-3, 1.0]", "Kp = [1.0, 1e-3]", 1), "roll.Kp", "hi must be >= lo"),
    (GOOD.replace("Kp = [1e-3, 1.0]", "Kp = [0, 1.0]", 1), "roll.Kp", "lo > 0"),
    (GOOD.replace("Ki = [1e-3, 5.0]", "Ki = [1e-3, 5.0, 7.0]", 1), "roll.Ki", "[lo, hi]"),
    (GOOD.replace("K_bar = 10.0", "K_bar = \"fast\"", 1), "roll.K_bar", "\"rule\""),
    (GOOD.replace("K_bar = 10.0\n[pitch]", "K_bar = 10.0\nKpp = 1\n[pitch]", 1), "roll.Kpp", "unknown key"),
    (GOOD.replace("N = 108.76", "N = \"fast\"", 1), "roll.N", "must be a number"),
    (GOOD.replace('airframe = "default"', 'airframe = "nowhere.toml"'), "airframe", "file not found"),
    (GOOD.replace("[yaw]", "[yawx]"), "yawx", "unknown key"),
    (GOOD + "[synthesis]\ngrid = [1e4, 1e-4, 100]\n", "synthesis.grid", "w_max must be > w_min"),
    (GOOD + "[synthesis]\nstarts = 0\n", "synthesis.starts", "must be >= 1"),
    (GOOD.replace("W_S = { dc = 1e-4, freq = 13.0, mag = 1.0, hf = 1.5 }\n", ""), "yaw.W_S", "missing key"),
]


@pytest.mark.parametrize("text,key,reason", BAD)
def test_bad_files_one_clear_line(tmp_path, text, key, reason):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(TuningError) as ei:
        load_tuning(f)
    msg = str(ei.value)
    assert "\n" not in msg
    assert msg.startswith(f"{f}: {key}: "), msg
    assert reason in msg, msg


def test_missing_file():
    with pytest.raises(TuningError, match=r"nope\.toml: <file>: file not found"):
        load_tuning("nope.toml")


def test_cli_bad_file_prints_one_line_and_exits_2(tmp_path, capsys):
    f = tmp_path / "bad.toml"
    f.write_text(GOOD.replace("mag = 1.0, hf = 1.5", "mag = 1.0, hf = 1.0"))
    rc = main(["tune", str(f), "--out", str(tmp_path / "g.toml")])
    err = capsys.readouterr().err
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1
    assert lines[0].startswith(f"offboard tune: error: {f}: yaw.W_S.hf:")
    assert not (tmp_path / "g.toml").exists()


def test_cli_usage_errors(capsys):
    assert main(["tune"]) == 2
    assert "a tuning file is required" in capsys.readouterr().err
    assert main(["tune", "--robustness", "x.toml", "--gain-range", "2,1"]) == 2
    assert "--gain-range" in capsys.readouterr().err


def test_rule_for_K_bar(tmp_path):
    from offboard.tuning.gains import tune

    f = tmp_path / "t.toml"
    f.write_text(GOOD + "[synthesis]\nstarts = 2\n")
    doc = tune(load_tuning(f))
    y = doc["yaw"]
    assert y["K_bar"] == pytest.approx(y["bandwidth"] / 10.0)
    assert y["separation"] == pytest.approx(10.0) and y["separation_ok"]
    assert math.isfinite(y["K_r"])


def test_dict_source_in_messages():
    with pytest.raises(TuningError, match=r"^<dict>: roll: missing table"):
        tuning_from_dict({})


def test_special_binary_and_deep_files_are_one_clear_line(tmp_path):
    """Issue 12 points 7-8: a FIFO hung, /dev/zero was read without bound, binary bytes and arrays
    nested 5000 deep were tracebacks (UnicodeDecodeError, RecursionError)."""
    import os

    os.mkfifo(tmp_path / "fifo.toml")
    (tmp_path / "zero.toml").symlink_to("/dev/zero")
    (tmp_path / "utf16.toml").write_bytes(GOOD.encode("utf-16"))
    (tmp_path / "deep.toml").write_text("x = " + "[" * 5000 + "]" * 5000 + "\n")
    (tmp_path / "big.toml").write_text(GOOD + "#" * (1 << 20))
    for name, reason in (("fifo.toml", "is a FIFO"), ("zero.toml", "is a character device"),
                         ("utf16.toml", "not UTF-8 text: byte 0xff at offset 0 (a UTF-16 byte-order mark"),
                         ("deep.toml", "not valid TOML here: arrays or tables nested more than 32 deep"),
                         ("big.toml", "larger than 1 MiB"),
                         (".", "is a directory")):
        with pytest.raises(TuningError) as ei:
            load_tuning(tmp_path / name)
        assert ei.value.key == "<file>" and ei.value.reason.startswith(reason), (name, str(ei.value))
