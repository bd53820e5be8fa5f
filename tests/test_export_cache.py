"""The ONNX export caches (a run's network, the backbone) are checked, private and leave nothing behind.

Whatever is tampered with in the cache (another run's network under this run's key, the anchor
bank's rows reversed, an output scaled), `transcamp localize` gives the poses of the untampered
export: the check rejects it, says so in one line and the export is made again.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import copy_test_images, tiny_run

from transcamp import exported
from transcamp.localize import localize
from transcamp.model import runtime as rt

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

ANCHORED = ("model.anchor=retrieval", "model.anchor_geometry=true", "model.anchor_votes=3", "train.anchor_exclude=1")


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory, synth_scene) -> Path:
    return tiny_run(tmp_path_factory, synth_scene)


@pytest.fixture(scope="module")
def query_folder(tmp_path_factory, synth_scene) -> Path:
    return copy_test_images(tmp_path_factory.mktemp("cache-query"), synth_scene, 6)


def poses(run_dir: Path, query_folder: Path, out: Path):
    res = localize(run_dir, query_folder, out, sequential=True, device="cpu", progress=False)
    return res.q, res.t


def exported_poses(run_dir: Path, query_folder: Path, tmp_path: Path):
    """The poses of the run's export (made first where it is not cached)."""
    poses(run_dir, query_folder, tmp_path / "first.txt")
    assert exported.load_exported_run(run_dir, "cpu") is not None
    return poses(run_dir, query_folder, tmp_path / "ref.txt")


def scaled_output(data: bytes, output: str, factor: float) -> bytes:
    """The ONNX model ``data`` with its output ``output`` multiplied by ``factor`` (a Mul node added)."""
    proto = onnx.load_model_from_string(data)
    for node in proto.graph.node:
        node.output[:] = [f"{output}__raw" if o == output else o for o in node.output]
    proto.graph.initializer.append(onnx.numpy_helper.from_array(np.array(factor, np.float32), f"{output}__factor"))
    proto.graph.node.append(onnx.helper.make_node("Mul", [f"{output}__raw", f"{output}__factor"], [output]))
    return proto.SerializeToString()


@pytest.fixture(scope="module")
def other_export(run_dir, query_folder, tmp_path_factory) -> Path:
    """The cached export of another run of the same network: the run copied with another pose
    normaliser in its checkpoint (another key, other translations)."""
    other = tmp_path_factory.mktemp("other") / "run"
    shutil.copytree(run_dir, other)
    ckpt = torch.load(other / "checkpoint.pt", weights_only=True)
    for norm in ckpt["normalizers"]:
        norm["scale"], norm["mean"] = norm["scale"] * 3.0, [m + 1.0 for m in norm["mean"]]
    torch.save(ckpt, other / "checkpoint.pt")
    assert exported.network_path(other) != exported.network_path(run_dir)
    poses(other, query_folder, other / "poses.txt")
    return exported.network_path(other)


def rewrite_sidecar(path: Path) -> None:
    """A sidecar for ``path`` that lists the files now there under ``path``'s own key."""
    side = exported.sidecar_path(path)
    meta = json.loads(side.read_text())
    meta["key"] = path.stem
    meta["sha256"] = {f.name: rt.sha256_hex(f.read_bytes()) for f in (path, exported.bank_path(path)) if f.exists()}
    side.write_text(json.dumps(meta))


def assert_rebuilt(path: Path, err: str) -> None:
    """One warning line named the rejected file, and the export was made again: it passes its check
    (sidecar, digests, key), and :func:`assert_same_poses` shows it is not the tampered one."""
    assert f"transcamp: warning: {path.parent}" in err and "deleted, it is made again" in err
    assert len([line for line in err.splitlines() if "transcamp: warning:" in line]) == 1
    assert exported.ExportedLocalizer(path).meta["variant"]  # passes its check


def assert_same_poses(got, ref) -> None:
    """The untampered network's poses: a re-export may round a folded constant differently in its last
    bit (MKL's results depend on memory alignment), so to 1e-5; a tampered export was off by 1-2 units."""
    np.testing.assert_allclose(got[0], ref[0], atol=1e-5)
    np.testing.assert_allclose(got[1], ref[1], atol=1e-5)


@pytest.mark.parametrize("tamper", ["other run", "other run, sidecar rewritten", "scaled t", "no sidecar"])
def test_a_tampered_network_export_is_rebuilt_and_gives_the_same_poses(tamper, run_dir, query_folder, other_export,
                                                                        tmp_path, capsys):
    ref = exported_poses(run_dir, query_folder, tmp_path)
    path = exported.network_path(run_dir)
    good = path.read_bytes()
    if tamper.startswith("other run"):
        for a, b in zip(exported.export_files(other_export), exported.export_files(path)):
            if a.exists():
                shutil.copy(a, b)
        if tamper.endswith("rewritten"):  # the sidecar agrees: only the key in the ONNX tells
            rewrite_sidecar(path)
            with pytest.raises(rt.StaleCache, match="exported for run key"):
                exported.ExportedLocalizer(path)
    elif tamper == "scaled t":
        path.write_bytes(scaled_output(good, "t", 2.0))
    else:
        exported.sidecar_path(path).unlink()
    capsys.readouterr()
    got = poses(run_dir, query_folder, tmp_path / "again.txt")
    assert_rebuilt(path, capsys.readouterr().err)
    assert_same_poses(got, ref)


def test_reversed_bank_rows_are_rebuilt_and_give_the_same_poses(tmp_path_factory, synth_scene, query_folder,
                                                                tmp_path, capsys):
    run_dir = tiny_run(tmp_path_factory, synth_scene, "transcamp", *ANCHORED, label="exported-anchors")
    ref = exported_poses(run_dir, query_folder, tmp_path)
    path = exported.network_path(run_dir)
    bank = exported.bank_path(path)
    rows = np.load(bank)
    np.save(bank, rows[::-1].copy())
    capsys.readouterr()
    got = poses(run_dir, query_folder, tmp_path / "again.txt")
    err = capsys.readouterr().err
    assert f"{bank}: its sha256 differs" in err
    assert_rebuilt(path, err)
    np.testing.assert_array_equal(np.load(bank), rows)
    assert_same_poses(got, ref)


def test_the_backbone_export_is_checked_when_loaded(tmp_path, capsys):
    """A scaled output, a copy of another weights' export, an export without sidecar: each is
    rebuilt (the backbone is built again) and gives PyTorch's features, never its own."""
    from transcamp.model import build_backbone

    name = "efficientnet_lite0"
    built = []

    def build():
        built.append(1)
        return build_backbone(name, "imagenet")

    images = rt.check_images(1)
    ref = rt.load_runtime_backbone(name, "imagenet", "onnxruntime", build, folder=tmp_path)(images)
    (path,) = tmp_path.glob("*.onnx")
    good = path.read_bytes()
    tampers = {"scaled": lambda: path.write_bytes(scaled_output(good, "pooled", 1.5)),
               "foreign key": lambda: path.with_suffix(".json").write_text(
                   path.with_suffix(".json").read_text().replace(path.stem, "resnet18-imagenet-x-v2")),
               "no sidecar": lambda: path.with_suffix(".json").unlink()}
    for label, tamper in tampers.items():
        tamper()
        built.clear()
        capsys.readouterr()
        got = rt.load_runtime_backbone(name, "imagenet", "onnxruntime", build, folder=tmp_path)(images)
        assert built, label
        np.testing.assert_allclose(got, ref, atol=1e-5, err_msg=label)  # (a scaled export was off by 50 %)
        err = capsys.readouterr().err
        assert f"transcamp: warning: {path.with_suffix('')}." in err and "made again" in err, label
        assert rt.read_cached(path.with_suffix(".json"), path.stem)[path.name], label  # (passes its check)


def test_cache_folders_are_private_and_files_0600(run_dir, tmp_path, monkeypatch):
    from transcamp.export import cache_network
    from transcamp.model import build_backbone
    from transcamp.runs import load_run

    monkeypatch.setenv("TRANSCAMP_CACHE", str(tmp_path / "cache"))
    old = os.umask(0o002)
    try:
        path = cache_network(load_run(run_dir))
        rt.load_runtime_backbone("efficientnet_lite0", "imagenet", "onnxruntime",
                                 lambda: build_backbone("efficientnet_lite0", "imagenet"))
    finally:
        os.umask(old)
    for folder in (exported.networks_dir(), rt.export_dir()):
        assert stat.S_IMODE(folder.stat().st_mode) == 0o700, folder
        files = list(folder.iterdir())
        assert len(files) >= 2
        for f in files:
            assert stat.S_IMODE(f.stat().st_mode) == 0o600, f
    assert exported.sidecar_path(path).is_file()


def test_a_cache_folder_of_another_user_is_never_read(run_dir, query_folder, tmp_path, monkeypatch):
    from transcamp.errors import TransCampError
    from transcamp.export import cache_network
    from transcamp.runs import load_run

    exported_poses(run_dir, query_folder, tmp_path)
    path = exported.network_path(run_dir)
    path.write_bytes(scaled_output(path.read_bytes(), "t", 2.0))
    rewrite_sidecar(path)  # passes its check: only the folder's owner tells
    tampered = path.read_bytes()
    run = load_run(run_dir)
    uid = os.getuid()
    monkeypatch.setattr(os, "getuid", lambda: uid + 1)
    assert exported.load_exported_run(run_dir, "cpu") is None
    with pytest.raises(TransCampError, match="belongs to another user.*TRANSCAMP_CACHE"):
        cache_network(run)
    monkeypatch.undo()
    assert path.read_bytes() == tampered
    path.unlink()


STALL = """
import sys, time
import transcamp.export as ex
from transcamp.runs import load_run

def stall(*args, **kwargs):
    print("exporting", flush=True)
    time.sleep(120)

ex.verify = stall
ex.cache_network(load_run(sys.argv[1]))
"""


def test_an_export_killed_midway_leaves_nothing_behind(run_dir, query_folder, tmp_path):
    """A real SIGKILL while the network is exported: the next localize removes its file."""
    path = exported.network_path(run_dir)
    for f in exported.export_files(path):
        f.unlink(missing_ok=True)
    proc = subprocess.Popen([sys.executable, "-c", STALL, str(run_dir)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "exporting"
        parts = [f for f in path.parent.iterdir() if f"{path.stem}.{rt.HOST}-{proc.pid}.part.onnx" in f.name]
        assert len(parts) == 1, sorted(path.parent.iterdir())
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    (part,) = parts
    assert part.is_file()  # what the killed process left
    poses(run_dir, query_folder, tmp_path / "p.txt")
    assert not part.exists() and path.is_file()
    assert not [f for f in path.parent.iterdir() if ".part." in f.name or f.name.endswith(".tmp")]


def test_leftovers_go_by_their_process_and_their_age(tmp_path):
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live = tmp_path / f".a.{rt.HOST}-{sleeper.pid}.part.onnx.x0y_1.tmp"
        live_old = tmp_path / f"b.{rt.HOST}-{sleeper.pid}.part.onnx"
        other_host = tmp_path / f"c.elsewhere-{sleeper.pid + 1}.part.onnx"
        fresh_tmp, old_tmp = tmp_path / ".d.onnx.x1.tmp", tmp_path / ".e.onnx.x2.tmp"
        keep = tmp_path / "f.onnx"
        for f in (live, live_old, other_host, fresh_tmp, old_tmp, keep):
            f.write_bytes(b"x")
        hour_ago = time.time() - rt.LEFTOVER_AGE_S - 10
        for f in (live_old, old_tmp, keep):
            os.utime(f, (hour_ago, hour_ago))
        dead = rt.part_path(tmp_path / "g.onnx")
        dead = dead.with_name(dead.name.replace(f"-{os.getpid()}.", f"-{2 ** 22 + 7}."))
        dead_tmp = tmp_path / f".{dead.name}.k3x_9.tmp"
        for f in (dead, dead_tmp):
            f.write_bytes(b"x")
        removed = set(rt.remove_leftovers(tmp_path))
        assert removed == {live_old, old_tmp, dead, dead_tmp}
        assert all(f.exists() for f in (live, other_host, fresh_tmp, keep))
    finally:
        sleeper.kill()
        sleeper.wait()


def test_a_sidecar_is_checked_before_any_file_is_trusted(tmp_path):
    art, side = tmp_path / "k.onnx", tmp_path / "k.json"
    rt.write_cached(side, "k", {art: b"model"}, note="extra")
    assert rt.read_cached(side, "k") == {"k.onnx": b"model"}
    assert stat.S_IMODE(art.stat().st_mode) == stat.S_IMODE(side.stat().st_mode) == 0o600
    with pytest.raises(rt.StaleCache, match="made for key 'k', not 'other'"):
        rt.read_cached(side, "other")
    cases = [("its sha256 differs", lambda: art.write_bytes(b"modem")),
             ("not a file beside it", lambda: side.write_text(json.dumps({"key": "k", "sha256": {"../k.onnx": "0"}}))),
             ("unreadable sidecar", lambda: side.write_text("{")),
             ("no sha256 table", lambda: side.write_text("{}")),
             ("no sidecar", side.unlink)]
    for message, tamper in cases:
        tamper()
        with pytest.raises(rt.StaleCache, match=message):
            rt.read_cached(side, "k")


def test_a_reader_waits_for_an_export_another_process_is_writing(tmp_path):
    """An export whose sidecar is not written yet, while its writer holds the entry's lock, is waited
    for, not deleted as damaged: two processes on a fresh cache once deleted each other's exports."""
    import subprocess
    import sys
    import time

    from transcamp.model import build_backbone

    name = "efficientnet_lite0"
    rt.load_runtime_backbone(name, "imagenet", "onnxruntime", lambda: build_backbone(name, "imagenet"), folder=tmp_path)
    (path,) = tmp_path.glob("*.onnx")
    sidecar = path.with_suffix(".json")
    kept = sidecar.read_bytes()
    reader = ("import sys; from transcamp.model import runtime as rt\n"
              "def build(): sys.exit('rebuilt')\n"
              f"rt.load_runtime_backbone({name!r}, 'imagenet', 'onnxruntime', build, folder={str(tmp_path)!r})\n"
              "print('read')\n")
    with rt.entry_lock(sidecar):  # a writer between its ONNX file and its sidecar
        sidecar.unlink()
        proc = subprocess.Popen([sys.executable, "-c", reader], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        time.sleep(2.0)
        assert proc.poll() is None  # waiting for the lock
        sidecar.write_bytes(kept)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 0 and out.strip() == "read", err
    assert "deleted" not in err and path.is_file()
