"""Rig loading: the presets validate; every bad rig gets its one-line message."""

from __future__ import annotations

import copy
import tomllib
from fractions import Fraction

import pytest

from rigs.errors import RigError
from rigs.exposure import format_exposure, parse_exposure
from rigs.model import load_rig, parse_rig, preset_path

PRESETS = ["parthenon", "virtual"]


@pytest.mark.parametrize("name", PRESETS)
def test_presets_validate(name):
    rig = load_rig(preset_path(name))
    assert {c.role for c in rig.cameras} == {"structure", "probe"}
    kinds = [s.kind for s in rig.probe.spheres]
    assert kinds == ["mirror", "black", "diffuse"]
    assert rig.probe.sphere("mirror").reflectance == (0.52, 0.52, 0.52)
    assert rig.probe.sphere("diffuse").albedo == (0.30, 0.31, 0.32)
    assert rig.probe.sphere("mirror").radius_m == pytest.approx(0.0254)
    sunny = rig.plan("sunny")
    # the sunny probe bracket reaches the sun with ND: its fastest frame is 1/8000 s behind ND 3
    probe = sunny["probe"]
    i = min(range(probe.frames), key=lambda k: probe.exposures_s[k] * probe.nd_transmittance(k))
    assert probe.exposures_s[i] == Fraction(1, 8000) and probe.nd[i] == 3.0
    assert set(rig.plan("cloudy")) == {"structure", "probe"}
    assert rig.camera("structure").shutterbox_channel == 0


def test_virtual_rig_uses_ptpip_for_one_camera():
    rig = load_rig(preset_path("virtual"))
    assert {c.virtual.transport for c in rig.cameras} >= {"ptpip"}
    assert all(c.connection == "virtual" for c in rig.cameras)


def test_parthenon_urls():
    rig = load_rig(preset_path("parthenon"))
    assert rig.camera("structure").url == "usb://04a9:3294"


def _base() -> dict:
    return tomllib.loads(preset_path("parthenon").read_text())


def _set(doc, path, value):
    cur = doc
    for k in path[:-1]:
        cur = cur[k]
    if value is _DEL:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value


_DEL = object()

BAD = [
    (["colour"], "blue", "colour: unknown key"),
    (["name"], 3, "name: expected a string, got an integer"),
    (["camera", 1, "trigger"], "usb", "camera[1].trigger: expected 'ptp' or 'shutterbox:<n>', got 'usb'"),
    (["camera", 0, "role"], "sky", "camera[0].role: expected one of 'structure', 'probe', got 'sky'"),
    (["camera", 1, "id"], "structure", "camera[1].id: two cameras have the id 'structure'"),
    (["camera", 0, "usb_vendor"], "zz", "camera[0].usb_vendor: expected a hex USB id like '04a9', got 'zz'"),
    (["camera", 0, "gain"], -1.0, "camera[0].gain: must be > 0"),
    (["camera", 0, "lens"], "50mm", "camera[0].lens: unknown key"),
    (["camera", 0, "trigger"], "shutterbox:9", "camera[0].trigger: channel 9 is out of range"),
    (["camera", 1, "trigger"], "shutterbox:0", "camera: two cameras share shutterbox channel 0"),
    (["bracket", 0, "exposures_s", 1], "1/0", "bracket[0].exposures_s[1]: exposure '1/0' divides by zero"),
    (["bracket", 0, "exposures_s", 0], "fast", "bracket[0].exposures_s[0]: expected an exposure like"),
    (["bracket", 0, "exposures_s", 0], 0.001, "bracket[0].exposures_s[0]: expected a string like \"1/125\""),
    (["bracket", 0, "exposures_s"], [], "bracket[0].exposures_s: expected a non-empty array"),
    (["bracket", 0, "camera"], "drone", "bracket[0].camera: camera 'drone' is not defined in [[camera]]"),
    (["bracket", 0, "iso"], 100.5, "bracket[0].iso: expected an integer, got a number"),
    (["bracket", 1, "nd"], [3.0], "bracket[1].nd: has 1 values for 9 exposures"),
    (["bracket", 0, "f_number"], _DEL, "bracket[0].f_number: missing required key"),
    (["probe", "camera"], "nobody", "probe.camera: camera 'nobody' is not defined in [[camera]]"),
    (["probe", "camera"], "structure", "probe.camera: camera 'structure' does not have role 'probe'"),
    (["probe", "spheres", 0, "reflectance"], [0.52, -0.1, 0.52], "probe.spheres[0].reflectance: must be >= 0"),
    (["probe", "spheres", 2, "albedo"], [0.3, 0.31], "probe.spheres[2].albedo: expected [r, g, b]"),
    (["probe", "spheres", 2, "albedo"], [0.3, 0.0, 0.3], "probe.spheres[2].albedo: must be > 0 in every channel"),
    (["probe", "spheres", 1, "kind"], "glass",
     "probe.spheres[1].kind: expected one of 'mirror', 'black', 'diffuse', got 'glass'"),
    (["probe", "spheres", 0, "diameter_mm"], 0, "probe.spheres[0].diameter_mm: must be > 0"),
    (["probe", "spheres", 0, "albedo"], [0.5, 0.5, 0.5],
     "probe.spheres[0].albedo: a mirror sphere has 'reflectance', not 'albedo'"),
    (["shutterbox", "baud"], "fast", "shutterbox.baud: expected an integer, got a string"),
    (["site", "latitude_deg"], 123.0, "site.latitude_deg: must be <= 90"),
]


@pytest.mark.parametrize("path,value,message", BAD,
                         ids=[m.split(":")[0] + "-" + str(i) for i, (_, _, m) in enumerate(BAD)])
def test_bad_rig_messages(tmp_path, path, value, message):
    doc = copy.deepcopy(_base())
    _set(doc, path, value)
    with pytest.raises(RigError) as err:
        parse_rig(doc, source="bad.toml")
    text = str(err.value)
    assert text.startswith("bad.toml: "), text
    assert message in text, text
    assert "\n" not in text


def test_shutterbox_trigger_needs_a_box():
    doc = _base()
    del doc["shutterbox"]
    with pytest.raises(RigError, match=r"camera\[0\].trigger: 'shutterbox:0' needs a \[shutterbox\] table"):
        parse_rig(doc, source="r.toml")


def test_file_errors(tmp_path):
    with pytest.raises(RigError, match="no such rig file"):
        load_rig(tmp_path / "missing.toml")
    bad = tmp_path / "broken.toml"
    bad.write_text("name = \n")
    with pytest.raises(RigError, match=r"broken.toml: invalid TOML"):
        load_rig(bad)
    with pytest.raises(RigError, match="is a directory"):
        load_rig(tmp_path)


def test_unknown_plan():
    rig = load_rig(preset_path("parthenon"))
    with pytest.raises(RigError, match=r"no bracket plan 'night' \(plans: sunny, cloudy\)"):
        rig.plan("night")


@pytest.mark.parametrize("text,value", [("1/8000", Fraction(1, 8000)), ("1/3", Fraction(1, 3)),
                                        ("30", Fraction(30)), ("0.5", Fraction(1, 2)),
                                        ("2.5", Fraction(5, 2)), ("1/2.5", Fraction(2, 5))])
def test_parse_exposure(text, value):
    assert parse_exposure(text) == value
    assert parse_exposure(format_exposure(value)) == value


@pytest.mark.parametrize("text", ["1/0", "0", "-1/8", "abc", "", "1//8", True])
def test_parse_exposure_rejects(text):
    with pytest.raises(ValueError):
        parse_exposure(text)


def test_rig_snapshot_is_json(tmp_path):
    import json

    rig = load_rig(preset_path("virtual"))
    snap = json.loads(json.dumps(rig.to_dict()))
    assert snap["brackets"][1]["exposures_s"][0] == "1/8000"
    assert snap["cameras"][1]["virtual"]["transport"] == "ptpip"


@pytest.mark.parametrize("name", PRESETS)
def test_rig_from_dict_inverts_to_dict(name):
    import json

    from rigs.model import Rig

    rig = load_rig(preset_path(name))
    snap = json.loads(json.dumps(rig.to_dict()))  # as session.json holds it
    back = Rig.from_dict(snap)
    assert back == rig
    assert back.source == rig.source
    assert back.plan("sunny")["probe"].exposures_s == rig.plan("sunny")["probe"].exposures_s
    assert Rig.from_dict(back.to_dict()) == rig


def test_rig_from_dict_keeps_fresnel_and_hints():
    from rigs.model import Fresnel, Rig

    doc = _base()
    doc["probe"]["spheres"][0]["fresnel"] = {"n": [1.5, 1.5, 1.5], "k": [3.0, 3.1, 3.2]}
    doc["probe"]["spheres"][2]["center_px"] = [100.0, 80.5]
    doc["probe"]["spheres"][2]["radius_px"] = 12.0
    rig = parse_rig(doc, source="r.toml")
    back = Rig.from_dict(rig.to_dict())
    assert back == rig
    assert back.probe.spheres[0].fresnel == Fresnel((1.5, 1.5, 1.5), (3.0, 3.1, 3.2))


def test_rig_from_dict_rejects_a_bad_snapshot_in_one_line():
    from rigs.model import Rig

    snap = load_rig(preset_path("virtual")).to_dict()
    snap["cameras"][0]["trigger"] = "usb"
    with pytest.raises(RigError, match=r"^S/session.json: rig: camera\[0\]\.trigger: expected 'ptp'"):
        Rig.from_dict(snap, where="S/session.json: rig")
    with pytest.raises(RigError, match="expected a rig object, got list"):
        Rig.from_dict([], where="S/session.json: rig")
