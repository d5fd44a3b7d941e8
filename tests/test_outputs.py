"""diffhall.outputs: the one place that decides whether an output may be written now,
and the atomic writes that write it whole or not at all."""

from __future__ import annotations

import os

import pytest

import diffhall as dh
from diffhall import outputs


def temporaries(folder):
    return sorted(p.name for p in folder.iterdir() if ".tmp" in p.name)


def test_an_output_that_is_an_input_or_another_output_is_refused(tmp_path):
    scene = tmp_path / "scene.toml"
    scene.write_text("x")
    os.link(scene, tmp_path / "hard.toml")
    os.symlink(scene, tmp_path / "soft.toml")
    inputs = [("the scene file", scene)]
    for same in (scene, tmp_path / "." / "scene.toml", tmp_path / "hard.toml",
                 tmp_path / "soft.toml", tmp_path / "sub" / ".." / "scene.toml"):
        (tmp_path / "sub").mkdir(exist_ok=True)
        with pytest.raises(dh.InputError, match="is also the scene file"):
            outputs.check_outputs([("-o", same)], inputs)
    with pytest.raises(dh.InputError, match=r"--plot .*b\.png: is also the -o output"):
        outputs.check_outputs([("-o", tmp_path / "b.png"), ("--plot", tmp_path / "b.png")])
    assert outputs.check_outputs([("-o", tmp_path / "a.json"), ("--plot", None)],
                                 inputs) == [tmp_path / "a.json", None]


def test_names_and_paths_as_long_as_the_file_system_allows(tmp_path):
    longest = "n" * 250 + ".toml"
    assert len(longest) == 255
    path = outputs.check_output(tmp_path / longest, "-o")
    outputs.write_text(path, "whole")  # its temporary name fits too
    assert path.read_text() == "whole" and temporaries(tmp_path) == []
    with pytest.raises(dh.InputError, match="256 bytes long; the file system allows 255"):
        outputs.check_output(tmp_path / ("n" + longest), "-o")
    utf8 = "é" * 127 + ".t"  # 256 bytes in 129 characters
    with pytest.raises(dh.InputError, match="256 bytes long"):
        outputs.check_output(tmp_path / utf8)
    outputs.write_text(tmp_path / utf8[2:], "é")  # 252 bytes: written, temporary cut short
    deep = tmp_path.joinpath(*["d" * 200] * 21)
    with pytest.raises(dh.InputError, match="longer than the system allows|does not exist"):
        outputs.check_output(deep / "x.png")


@pytest.mark.parametrize("where, words", [
    ("missing/x.png", "the folder .*missing does not exist"),
    ("plain/x.png", "plain is not a folder"),
    ("plain/deeper/x.png", "plain is not a folder"),
    ("folder", "is a folder"),
    ("", "expected a file name"),
])
def test_folders_and_kinds_of_file_refused(tmp_path, where, words):
    (tmp_path / "plain").write_text("")
    (tmp_path / "folder").mkdir()
    with pytest.raises(dh.InputError, match=words):
        outputs.check_output(tmp_path / where if where else "", "-o")


def test_devices_are_not_replaced():
    with pytest.raises(dh.InputError, match="/dev/null: is not a regular file"):
        outputs.check_output("/dev/null", "-o")


def test_together_writes_all_or_none(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("old a")
    with pytest.raises(RuntimeError, match="second failed"):
        with outputs.together():
            outputs.write_text(a, "new a")
            with outputs.atomic_path(b) as tmp:
                tmp.write_text("half")
                raise RuntimeError("second failed")
    assert a.read_text() == "old a" and not b.exists() and temporaries(tmp_path) == []
    with outputs.together():
        outputs.write_text(a, "new a")
        outputs.write_text(b, "new b")
        assert a.read_text() == "old a"  # not before the block ends
    assert (a.read_text(), b.read_text()) == ("new a", "new b")
    assert temporaries(tmp_path) == []


def test_every_writer_goes_through_the_one_place(tmp_path, monkeypatch):
    """save_image, save_scene and the fit's outputs write through outputs.atomic_path."""
    import numpy as np

    seen = []
    real = outputs._temporary

    def spy(path):
        seen.append(path.name)
        return real(path)

    monkeypatch.setattr(outputs, "_temporary", spy)
    scene = dh.loads_scene('[camera]\neye = [0.0, 0.0, 5.0]\nlook_at = [0.0, 0.0, 0.0]\n'
                           'fov = 30.0\nwidth = 2\nheight = 2\n')
    dh.save_scene(scene, tmp_path / "s.toml")
    for ext in (".png", ".exr", ".npy"):
        dh.save_image(tmp_path / f"i{ext}", np.zeros((2, 2, 3)))
    assert seen == ["s.toml", "i.png", "i.exr", "i.npy"]
