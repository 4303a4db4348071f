"""Issue 17, "one schema" and "one loader": the flight file's keys are declared once, in
:data:`offboard.flight.config.KEYS`, and the reading, the TOML written to the run folder, the
dataclasses, the command-line overrides and ``summary()`` are checked here to derive from that one declaration;
the campaign file is refused in the one error shape of every user file (file, key, reason).
"""

from __future__ import annotations

import argparse
import dataclasses
import tomllib
from pathlib import Path

import pytest

from offboard.campaign.config import CampaignError, load_campaign
from offboard.files.userfile import KeyedFileError
from offboard.flight import config as fc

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


# ---- the flight file: one declaration (KEYS) --------------------------------------------------

FLIGHTS = ROOT / "flights"

#: fields of the sections' dataclasses that are not keys: resolved or derived values
DERIVED_FIELDS = {
    "control.hierarchical": {"source"},
    "trajectory.csv": {"t", "p", "yaw", "v", "a", "yaw_rate", "columns"},
    "excitation": {"dt", "values"},
}


def test_sections_are_the_tables_of_the_keys_and_each_has_its_dataclass():
    assert fc.SECTIONS == tuple(dict.fromkeys(k.section for k in fc.KEYS))
    classes = fc.section_classes()
    assert list(classes) and set(classes) == set(fc.SECTIONS)
    assert classes["control.command_filter"] is fc.CommandFilterConfig
    assert classes["trajectory.steps[]"] is fc.StepConfig


@pytest.mark.parametrize("section", fc.SECTIONS)
def test_every_key_is_a_field_of_its_dataclass_and_every_field_a_key(section):
    cls = fc.section_classes()[section]
    fields = {f.name for f in dataclasses.fields(cls)}
    keys = [k for k in fc.KEYS if k.section == section]
    subs = {n for n in fields if f"{section}.{n}" in fc.SECTIONS or f"{section}.{n}[]" in fc.SECTIONS}
    # a key that is not a field is input only, resolved into others, and never written
    for k in keys:
        assert k.leaf in fields or not k.written, k.name
    assert fields - {k.leaf for k in keys} - subs == DERIVED_FIELDS.get(section, set())


def _flat(d: dict, prefix: str = "") -> set[str]:
    out: set[str] = set()
    for k, v in d.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            out |= _flat(v, name + ".")
        elif isinstance(v, list) and v and isinstance(v[0], dict):
            for item in v:
                out |= _flat(item, name + "[].")
        else:
            out.add(name)
    return out


@pytest.mark.parametrize("name, overrides", [("waypoints_box", {}), ("circle_1p5", {"position_source": "mocap"}),
                                             ("ident_roll", {}), ("yaw30", {"law": "geodesic"}),
                                             ("lemniscate", {}), ("csv_helix", {})])
def test_the_file_as_flown_is_every_written_key_and_reads_back(name, overrides):
    cfg = fc.load_flight(FLIGHTS / f"{name}.toml", overrides, load_airframe=False)
    d = cfg.to_dict()
    written = _flat(d)
    by_name = {k.name: k for k in fc.KEYS}
    assert written <= set(by_name), written - set(by_name)
    for n in written:
        assert by_name[n].written, n
    # every written key of every table present is there, unless None or its condition fails
    present = {n.rsplit(".", 1)[0] for n in written}
    for k in fc.KEYS:
        if k.section not in present or not k.written:
            continue
        when = k.written_when
        ok = when is None or fc._dotted_get(cfg, when[0]) == when[1]
        value = fc._dotted_get(cfg, k.name) if "[]" not in k.name else 0
        assert (k.name in written) == (ok and value is not None), k.name
    assert ("link.mocap_url" in written) == (cfg.link.position_source == "mocap")
    assert "control.gains" not in written and "control.hierarchical.K_bar" not in written
    assert ("trajectory.waypoint_speed" in written) == (cfg.trajectory.kind == "waypoints")
    again = fc.flight_from_dict(tomllib.loads(cfg.to_toml()), source="again", base_dir=FLIGHTS, load_airframe=False)
    assert again == cfg


def test_a_waypoints_speed_is_input_only_resolved_into_its_time():
    cfg = fc.load_flight(FLIGHTS / "waypoints_speed.toml", load_airframe=False)
    d = cfg.to_dict()
    assert all(set(w) == {"t", "position", "yaw_deg"} for w in d["trajectory"]["waypoints"])


def test_overrides_are_derived_from_their_keys():
    p = argparse.ArgumentParser()
    fc.add_override_arguments(p)
    actions = {a.dest: a for a in p._actions}
    for name, dotted in fc.OVERRIDES.items():
        spec = next(k for k in fc.KEYS if k.name == dotted)
        a = actions[name]
        assert a.help == fc.override_help(name)[1]
        assert a.help.startswith(dotted) and spec.default_str() in a.help
        if spec.choices:
            assert spec.range_str() in a.help
        if spec.type == "boolean":
            assert isinstance(a, argparse.BooleanOptionalAction)
        else:
            assert a.type is {"float": float, "integer": int, "string": str}[spec.type], name
    args = p.parse_args(["--seed", "3", "--speed", "2.5", "--no-lockstep", "--position-source", "mocap"])
    assert fc.overrides_from_args(args) == {"seed": 3, "speed": 2.5, "lockstep": False, "position_source": "mocap"}
    assert "mock.saturation: (0, 1]" in fc.override_help("saturation")[1]


def test_a_section_is_read_by_its_keys_declaration():
    """The reader takes type, range and default from the Key alone (no second spelling)."""
    r = fc._Reader("X", {})
    got = r.section({"control": {"command_filter": {"omega_n": 20}}}, "control.command_filter")
    xi = next(k for k in fc.KEYS if k.name == "control.command_filter.xi")
    assert got == {"omega_n": 20.0, "xi": xi.default} and isinstance(got["omega_n"], float)
    with pytest.raises(fc.FlightFileError) as e:
        r.section({"control": {"command_filter": {}}}, "control.command_filter")
    assert str(e.value) == "X: control.command_filter.omega_n: missing required key"
    with pytest.raises(fc.FlightFileError) as e:
        r.section(None, "trajectory.steps[]", {"t": "a"}, "trajectory.steps[3]")
    assert str(e.value) == "X: trajectory.steps[3].t: expected a number, got string 'a'"


# ---- summary(): the digest derives from KEYS -------------------------------------------------------
#: each shipped flight's summary() as the hand-written digest printed it before it was derived from
#: KEYS (issue 17), the repository's folder written <repo>/
DIGEST_GOLDEN = ROOT / "tests" / "fixtures" / "digest" / "shipped_flights.txt"


def _golden_digests() -> dict[str, str]:
    text = DIGEST_GOLDEN.read_text(encoding="utf-8")
    return {head: body.rstrip("\n") for head, _, body in
            (block.partition("\n") for block in text.split("===== ")[1:])}


def test_the_shipped_flights_digest_is_what_the_hand_written_one_printed():
    golden = _golden_digests()
    shipped = sorted(p.relative_to(ROOT).as_posix() for p in FLIGHTS.glob("*.toml") if p.stem != "rigidbody_spinup")
    assert sorted(golden) == shipped
    for name, want in golden.items():
        got = fc.load_flight(ROOT / name).summary().replace(f"{ROOT}/", "<repo>/")
        assert got == want, name


def test_the_digest_places_only_keys_and_every_shown_key():
    """Every ``{key}`` of DIGEST is a key of KEYS and shown (``digest=True``); every key declared
    ``digest=True`` is placed by a line (else it would fall to the generic lines after them)."""
    names = {k.name for k in fc.KEYS}
    placed = fc.digest_keys()
    assert placed <= names
    assert {k.name for k in fc.KEYS if k.digest} == placed
    for line in fc.DIGEST:
        for p in line.parts:
            for derived, name, _ in fc._PLACEHOLDER.findall(p if isinstance(p, str) else p[0]):
                assert (name in fc._DIGEST_DERIVED) if derived else (name in names), (line.label, name)


def _with_keys(monkeypatch, keys):
    monkeypatch.setattr(fc, "KEYS", tuple(keys))
    monkeypatch.setattr(fc, "_KEY_BY_NAME", {k.name: k for k in keys})
    monkeypatch.setattr(fc, "_SECTION_KEYS", {sec: tuple(k for k in keys if k.section == sec)
                                              for sec in dict.fromkeys(k.section for k in keys)})


def test_a_new_key_shows_in_the_digest_without_editing_it(monkeypatch):
    """A key added to KEYS (here the hierarchical table's ``source``, a field that is no key yet)
    and a key whose declaration turns ``digest=True`` show, on a line of their table after the
    lines DIGEST places and before the overrides, with no edit to DIGEST or summary()."""
    cfg = fc.load_flight(FLIGHTS / "yaw30.toml", {"seed": 7}, load_airframe=False)
    before = cfg.summary().splitlines()
    new = fc.Key("control.hierarchical.source", "string", "K_r", "", "Where K_r came from.")
    keys = [dataclasses.replace(k, digest=True) if k.name == "safety.max_tilt_deg" else k for k in fc.KEYS]
    _with_keys(monkeypatch, keys + [new])
    after = cfg.summary().splitlines()
    assert after == before[:-1] + ["control.hierarchical source = K_r", "safety      max_tilt_deg = 70 deg",
                                   "overrides   mock.seed = 7"]


def test_the_digest_takes_units_and_formats_from_the_keys(monkeypatch):
    cfg = fc.load_flight(FLIGHTS / "yaw30.toml", {"feedforward": False, "seed": 7}, load_airframe=False)
    text = cfg.summary()
    assert "feedforward off" in text and "seed 7" in text and "experiment 10 s" in text
    assert text.splitlines()[-1] == "overrides   control.feedforward = false, mock.seed = 7"
    keys = [dataclasses.replace(k, unit="min") if k.name == "flight.duration" else k for k in fc.KEYS]
    _with_keys(monkeypatch, keys)
    assert "experiment 10 min" in cfg.summary()
