"""Fuzz tests (hypothesis) of the Slicer inputs: markups files, the plan made from them and the
registration file: accepted, or refused typed with one line naming the file."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fuzzing import (
    fuzz_settings,
    json_files,
    refusal,
    toml_files,
    write,
)
from hypothesis import given
from slicer_scenes import known_transform, to_image

from usoctl.config import load_toml
from usoctl.errors import DataError
from usoctl.slicer.markups import markup_object, markups_document, read_markups_json
from usoctl.slicer.planning import cut_from_markups
from usoctl.slicer.registration import ImageRegistration, load_registration, registration_text

T = known_transform()
LINE = markup_object("Line", to_image(T, [[550.0, -50.0, 150.0], [550.0, -40.0, 150.0]]))
ABOVE = markup_object("Fiducial", to_image(T, [[550.0, -45.0, 170.0]]))
MARKUPS = markups_document([LINE, ABOVE])
REGISTRATION = registration_text(ImageRegistration(T))
REGISTRATION_DOC = {
    "registration": {
        "image_coordinate_system": "LPS",
        "image_in_base": T.tolist(),
        "residuals": {"fre_rms_mm": 0.1},
    }
}


@fuzz_settings(80)
@given(data=json_files(MARKUPS))
def test_markups_files_are_read_or_refused_typed(tmp_path_factory, data):
    path = write(tmp_path_factory.mktemp("m") / "cut.mrk.json", data)
    refusal(lambda: read_markups_json(path), str(path))
    try:
        markups = read_markups_json(path)
    except Exception:
        return
    reg = ImageRegistration(T)
    message = refusal(lambda: cut_from_markups(markups, reg))
    if message is None:
        cut = cut_from_markups(markups, reg)
        assert np.isclose(np.linalg.norm(cut.normal), 1.0)
        assert abs(float(cut.normal @ (cut.end_mm - cut.entry_mm))) < 1e-6 * (
            1.0 + float(np.linalg.norm(cut.end_mm - cut.entry_mm))
        )


@fuzz_settings(50)
@given(data=toml_files(REGISTRATION_DOC, REGISTRATION))
def test_registration_files_are_read_or_refused_typed(tmp_path_factory, data):
    path = write(tmp_path_factory.mktemp("r") / "reg.toml", data)
    refusal(lambda: load_registration(path), str(path))


def test_the_base_documents_are_accepted(tmp_path):
    path = tmp_path / "cut.mrk.json"
    path.write_text(json.dumps(MARKUPS))
    assert len(read_markups_json(path)) == 2
    reg = tmp_path / "reg.toml"
    reg.write_text(REGISTRATION)
    np.testing.assert_allclose(load_registration(reg).image_in_base, T, atol=1e-12)
    assert load_toml(reg)["registration"]["image_coordinate_system"] == "LPS"


def test_a_long_markup_type_is_echoed_shortened(tmp_path):
    """Found by the fuzz test: a 600-character markup type was echoed whole (607 characters)."""
    doc = json.loads(json.dumps(MARKUPS))
    doc["markups"][0]["type"] = "X" * 600
    path = tmp_path / "cut.mrk.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(DataError) as e:
        cut_from_markups(read_markups_json(path), ImageRegistration(T))
    assert "602 characters" in str(e.value) and len(str(e.value)) < 400
