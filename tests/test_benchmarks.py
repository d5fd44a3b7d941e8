"""The benchmark command runs end to end at a tiny size and writes its JSON.

No timing assertions: speed targets are checked by the benchmark itself.
"""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_benchmark_command_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    p = subprocess.run(
        [sys.executable, "-m", "benchmarks", "--sizes", "16", "--cases",
         "forward,gradient", "--repeats", "1", "--no-peer", "--legacy-size", "0",
         "--interleaved-repeats", "2", "--footprint-repeats", "0", "--dispersion-repeats", "0",
         "--out", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=300,
    )
    assert p.returncode == 0, p.stderr + p.stdout
    report = json.loads(out.read_text())
    forward, gradient = report["results"]
    assert forward["case"] == "forward" and forward["size"] == 16
    assert gradient["case"] == "gradient" and gradient["finite"] is True
    assert gradient["over_forward"] > 0
    assert forward["finite"] is True
    assert forward["median_s"] > 0 and forward["peak_mb"] > 0
    # ray queries = pixels x spp x tree segments x (1 + lights); bench.toml: depth 3, 2 lights
    assert forward["ray_queries"] == 16 * 16 * 1 * 15 * 3
    assert {c["target"] for c in report["targets"]} >= {"forward 256² [s]"}
    assert "median s" in p.stdout and "Mitsuba 3: not run" in p.stdout
    (interleaved,) = report["interleaved"]
    assert interleaved["size"] == 16 and interleaved["repeats"] == 2
    assert all(len(t) == 2 for t in interleaved["times_s"].values())
    assert interleaved["ratio_median"]["forward"] == 1.0
    assert interleaved["ratio_median"]["jacobian"] > 0
    assert "gradient / forward, interleaved (16²)" in {c["target"] for c in report["targets"]}


def test_the_footprint_case_reaches_the_table_and_its_target():
    # the footprints case's own run is left out above (six more compilations); its
    # report, as benchmarks.cases writes it, is summarised and printed here
    import io

    from benchmarks import run

    footprint = dict(case="footprints", size=256, repeats=3,
                     median_s={"forward_box": 0.055, "forward_none": 0.05,
                               "gradient_box": 0.2, "gradient_none": 0.19,
                               "jacobian_box": 0.3, "jacobian_none": 0.28},
                     ratio_median={"forward": 1.1, "gradient": 1.05, "jacobian": 1.07})
    report = run.summarise({"results": [], "interleaved": [], "footprints": [footprint],
                            "peer": None})
    (target,) = [c for c in report["targets"] if "footprints" in c["target"]]
    assert target["value"] == 1.1 and target["limit"] == 1.15 and target["met"] is True
    text = io.StringIO()
    run.print_table(report, file=text)
    assert "forward 0.0550 / 0.0500 (× 1.100)" in text.getvalue()


def test_point_sampled_turns_every_checker_filter_off():
    from benchmarks.cases import load_bench_scene, point_sampled

    scene = load_bench_scene(8)
    assert any(scene.materials.checker_box)
    assert not any(point_sampled(scene).materials.checker_box)


def test_the_dispersion_case_reaches_the_table():
    # its own run is left out of the command's test above; its report is printed here
    import io

    from benchmarks import run

    dispersion = dict(case="dispersion", size=64, height=36, channels=8, repeats=3,
                      compile_s={"dispersive": 6.0, "scalar": 4.0},
                      median_s={"dispersive": 0.4, "scalar": 0.05}, ratio_median=8.0)
    report = run.summarise({"results": [], "interleaved": [], "footprints": [],
                            "dispersion": [dispersion], "peer": None})
    text = io.StringIO()
    run.print_table(report, file=text)
    assert "64x36, C = 8, 3 rounds: dispersive 0.4000, one index 0.0500 (× 8.00)" in \
        text.getvalue()


def test_without_dispersion_traces_one_index_per_glass():
    import diffhall as dh
    from benchmarks.cases import DISPERSION_SCENE, without_dispersion

    scene = dh.load_scene(DISPERSION_SCENE)
    assert scene.dispersive and not without_dispersion(scene).dispersive


def test_the_peer_writes_meshes_as_ply_files_mitsuba_reads(tmp_path):
    import numpy as np

    from benchmarks.mitsuba_peer import write_ply

    corners = np.arange(18, dtype=float).reshape(2, 3, 3)
    normals = np.tile([0.0, 0.0, 2.0], (2, 3, 1))
    write_ply(str(tmp_path / "m.ply"), corners, normals)
    data = (tmp_path / "m.ply").read_bytes()
    header, body = data.split(b"end_header\n")
    assert b"element vertex 6" in header and b"element face 2" in header
    assert header.count(b"property float") == 6
    vertex = np.frombuffer(body[:6 * 6 * 4], "<f4").reshape(6, 6)
    np.testing.assert_array_equal(vertex[:, :3], corners.reshape(6, 3))
    np.testing.assert_array_equal(vertex[:, 3:], np.tile([0.0, 0.0, 1.0], (6, 1)))  # unit
    faces = np.frombuffer(body[6 * 6 * 4:], [("n", "u1"), ("index", "<i4", (3,))])
    assert faces["n"].tolist() == [3, 3]
    assert faces["index"].tolist() == [[0, 1, 2], [3, 4, 5]]


def test_the_objects_peer_says_why_it_is_skipped_without_mitsuba():
    import importlib.util

    import pytest

    if importlib.util.find_spec("mitsuba") is not None:
        pytest.skip("Mitsuba 3 is installed: the peer runs (benchmarks.objects)")
    p = subprocess.run([sys.executable, "-m", "benchmarks.mitsuba_peer", "objects", "8", "1"],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "Mitsuba 3 llvm_ad_rgb unavailable" in json.loads(p.stdout.splitlines()[-1])["skipped"]
