"""Corpora: a Sweet Home 3D catalogue made here, pybullet_data meshes, procedural shapes, user folders."""

from __future__ import annotations

import json
import shutil
import zipfile
from pathlib import Path

import numpy as np
import pytest
import trimesh

from pfs_cli.data.corpora import CorpusError, assign_split, load_manifest, write_manifest
from pfs_cli.data.corpus_sources import (
    check_sh3d_rotation,
    folder_corpus,
    procedural_corpus,
    pybullet_corpus,
    sh3d_catalogue_entries,
    sh3d_corpus,
)
from pfs_cli.mesh import load_mesh

OBJ = """mtllib box.mtl
v 0 0 0
v 2 0 0
v 2 1 0
v 0 1 0
v 0 0 4
v 2 0 4
v 2 1 4
v 0 1 4
vn 0 0 1
usemtl red
f 1 2 3
f 1 3 4
f 5 6 7
f 5 7 8
usemtl blue
f 1 2 6
f 1 6 5
f 4 3 7
f 4 7 8
f 1 4 8
f 1 8 5
f 2 3 7
f 2 7 6
"""
MTL = "newmtl red\nKd 1 0 0\nnewmtl blue\nKd 0 0 1\n"


def make_sh3f(path: Path) -> Path:
    """A two-model catalogue: a Y-up box (2 x 1 x 4: width 2, height 1, depth 4) and the same box lying
    Z-up with a modelRotation that stands it up; latin-1 properties with a non-ASCII name."""
    props = (
        "# test catalogue\nid=Test\nname=Test catalogue\nlicense=CC0\n"
        "id#1=box\nname#1=Bo\xeete\ncategory#1=Kitchen\nmodel#1=/cat/box/box.obj\nwidth#1=20\ndepth#1=40\nheight#1=10\n"
        "id#2=car\nname#2=Car\ncategory#2=Vehicles\nmodel#2=/cat/car/box.obj\nwidth#2=20\ndepth#2=10\nheight#2=40\n"
        "modelRotation#2=1 0 0 0 0 1 0 -1 0\n"
        "model#3=/cat/missing/x.obj\ncategory#3=Kitchen\n"
    )
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("PluginFurnitureCatalog.properties", props.encode("latin-1"))
        z.writestr("LICENSE.TXT", "CC0")
        for d in ("cat/box", "cat/car"):
            z.writestr(f"{d}/box.obj", OBJ)
            z.writestr(f"{d}/box.mtl", MTL)
    return path


def test_sh3d_catalogue_made_here(tmp_path):
    furn = tmp_path / "furniture"
    furn.mkdir()
    make_sh3f(furn / "test.sh3f")
    info, entries = sh3d_catalogue_entries(furn / "test.sh3f")
    assert info["license"] == "CC0" and [e["index"] for e in entries] == [1, 2, 3]
    assert entries[0]["name"] == "Bo\xeete" and entries[1]["rotation"] == [1, 0, 0, 0, 0, 1, 0, -1, 0]
    m = sh3d_corpus(tmp_path / "cache", furn, seed=0)
    ids = {e.id: e for e in m.entries}
    assert set(ids) == {"sh3d-test-001", "sh3d-test-002"}
    assert [s["id"] for s in m.skipped] == ["sh3d-test-003"]  # model not in the zip: reported
    box, car = ids["sh3d-test-001"], ids["sh3d-test-002"]
    assert car.split == "novel" and box.split in ("train", "val")  # Vehicles held out whole
    assert box.licence == "CC0" and box.up == "y" and box.faces == 12
    assert (Path(box.path).parent / "box.mtl").exists()  # the MTL came along
    assert car.path.endswith(".pfs.obj")  # rotated copy
    # the rotation p' = M p turns the file's z (4 long) into y (up): height 40 cm matches
    ext = trimesh.load(car.path, force="mesh", process=False).extents
    np.testing.assert_allclose(ext, [2, 4, 1], atol=1e-6)
    assert check_sh3d_rotation(car.path, [20, 40, 10]) < 1e-6
    assert check_sh3d_rotation(Path(car.path).with_name("box.obj"), [20, 40, 10]) > 0.5  # unrotated disagrees
    mesh = load_mesh(car.path, up=car.up)
    assert mesh.trimesh.extents[2] == pytest.approx(mesh.trimesh.extents.max())  # tallest along +Z after --up y
    # multi-part with materials: colours survive load_mesh
    assert load_mesh(box.path, up="y").has_color
    # manifest round trip
    p = write_manifest(m, tmp_path / "sh3d.json")
    m2 = load_manifest(p)
    assert [e.id for e in m2.entries] == [e.id for e in m.entries] and m2.skipped == m.skipped
    assert json.loads(p.read_text())["counts"]["novel"] == 1
    # a second run reuses the extracted files
    assert sh3d_corpus(tmp_path / "cache", furn).entries[1].path == car.path


def test_pybullet_meshes_and_the_nan_blob(tmp_path):
    pybullet_data = pytest.importorskip("pybullet_data")
    src = Path(pybullet_data.getDataPath())
    root = tmp_path / "pb"
    for k in ("000", "001", "168"):
        shutil.copytree(src / "random_urdfs" / k, root / "random_urdfs" / k)
    shutil.copy(src / "duck.obj", root / "duck.obj")
    for f in src.glob("duck*"):
        shutil.copy(f, root / f.name)
    for f in ("duckCM.png",):
        if (src / f).exists():
            shutil.copy(src / f, root / f)
    m = pybullet_corpus(data_dir=root)
    ids = {e.id for e in m.entries}
    assert {"pybullet-random-000", "pybullet-random-001", "pybullet-duck"} <= ids
    assert [s["id"] for s in m.skipped] == ["pybullet-random-168"]
    assert "NaN" in m.skipped[0]["reason"]
    assert all(e.up == "z" for e in m.entries if e.category == "random_urdfs")
    assert all(e.licence == "zlib" for e in m.entries)


def test_procedural_shapes(tmp_path):
    m = procedural_corpus(6, tmp_path, seed=3)
    assert len(m.entries) == 6 and not m.skipped
    again = procedural_corpus(6, tmp_path, seed=3)
    assert [e.path for e in again.entries] == [e.path for e in m.entries]
    from pfs_cli.data.procedural import make_shape

    a, b = make_shape(5), make_shape(5)
    np.testing.assert_array_equal(a.vertices, b.vertices)  # fixed by the seed
    asym = 0
    for s in range(20):
        mesh = make_shape(s)
        v = mesh.vertices - mesh.bounds.mean(axis=0)
        mirrored = v * [-1, 1, 1]
        # symmetric about x = 0 iff every mirrored vertex has a twin
        d = np.min(np.linalg.norm(mirrored[:, None] - v[None, ::7], axis=2), axis=1) if len(v) < 4000 else None
        if d is None or np.median(d) > 1e-3:
            asym += 1
    assert asym >= 14  # mostly asymmetric
    kinds = {load_mesh(e.path, up="z").trimesh.visual.kind for e in m.entries}
    assert kinds <= {"vertex", "texture"} and kinds


def test_user_folder_and_bad_folders(tmp_path):
    good = tmp_path / "mine" / "mugs"
    good.mkdir(parents=True)
    trimesh.creation.box().export(good / "a.obj")
    trimesh.creation.icosphere().export(good / "b.ply")
    (good / "broken.obj").write_text("not a mesh\n")
    (good / "notes.txt").write_text("ignored")
    m = folder_corpus(tmp_path / "mine", up="z", licence="mine")
    assert sorted(e.id for e in m.entries) == ["mine-mugs-a", "mine-mugs-b"]
    assert {e.category for e in m.entries} == {"mugs"}
    assert m.skipped and "broken.obj" in m.skipped[0]["reason"]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(CorpusError, match="no mesh files"):
        folder_corpus(empty)
    with pytest.raises(CorpusError, match="not a folder"):
        folder_corpus(tmp_path / "nope")
    only_bad = tmp_path / "bad"
    only_bad.mkdir()
    (only_bad / "x.obj").write_text("garbage")
    (only_bad / "y.stl").write_bytes(b"")
    with pytest.raises(CorpusError, match="none of the 2"):
        folder_corpus(only_bad)
    with pytest.raises(CorpusError, match="sweethome3d-furniture"):
        sh3d_corpus(tmp_path / "c", empty)
    (empty / "bad.sh3f").write_bytes(b"not a zip")
    m = sh3d_corpus(tmp_path / "c", empty)
    assert not m.entries and "not a readable" in m.skipped[0]["reason"]
    with pytest.raises(CorpusError, match="no such manifest"):
        load_manifest(tmp_path / "none.json")


def test_splits_are_fixed_and_hold_out_shares():
    ids = [f"procedural-{k}" for k in range(2000)]
    s = [assign_split(i, "procedural", 0, 0.15, 0.05) for i in ids]
    assert s == [assign_split(i, "procedural", 0, 0.15, 0.05) for i in ids]
    share = s.count("novel") / len(s)
    assert 0.12 < share < 0.18 and 0.03 < s.count("val") / len(s) < 0.07
    assert assign_split("x", "Characters", 0, 0.0, 0.05, ("Vehicles", "Characters")) == "novel"
    assert s != [assign_split(i, "procedural", 1, 0.15, 0.05) for i in ids]  # the seed changes them


def _manifest_of(tmp_path, name, n, split_of):
    from pfs_cli.data.corpora import Manifest, MeshEntry

    entries = [MeshEntry(f"{name}-{k}", name, f"seed {k}", f"/x/{name}-{k}.obj", "z", "CC0", "blob",
                         split=split_of(k), faces=100 * (k + 1)) for k in range(n)]
    return write_manifest(Manifest(name, entries), tmp_path / f"{name}.json")


def test_subset_by_ids_keeps_the_list_order_and_names_missing_ids(tmp_path):
    from pfs_cli.data.corpora import load_manifests, read_id_list, select_entries

    a = _manifest_of(tmp_path, "aa", 5, lambda k: "novel")
    b = _manifest_of(tmp_path, "bb", 5, lambda k: "val")
    ids = tmp_path / "set.ids"
    ids.write_text("# a comment line\nbb-3\naa-1  # why this one\n\naa-4\n")
    assert read_id_list(ids) == ["bb-3", "aa-1", "aa-4"]
    got = select_entries(load_manifests([a, b]), ids=read_id_list(ids))
    assert [e.id for e in got] == ["bb-3", "aa-1", "aa-4"] and [e.split for e in got] == ["val", "novel", "novel"]
    with pytest.raises(CorpusError, match="not in the manifests, e.g. zz-9"):
        select_entries(load_manifests([a]), ids=["aa-1", "zz-9"])
    ids.write_text("aa-1\naa-1\n")
    with pytest.raises(CorpusError, match="listed twice"):
        read_id_list(ids)


def test_random_subset_is_seeded_per_split_and_caps_faces(tmp_path):
    from pfs_cli.data.corpora import load_manifests, select_entries

    man = _manifest_of(tmp_path, "aa", 40, lambda k: "val" if k % 4 == 0 else "train")
    entries = load_manifests([man])
    got = select_entries(entries, counts={"train": 10, "val": 3}, max_faces=3000, seed=0)
    assert sum(e.split == "train" for e in got) == 10 and sum(e.split == "val" for e in got) == 3
    assert all(e.faces <= 3000 for e in got)
    assert [e.id for e in got] == [e.id for e in entries if e in got]  # manifest order
    assert [e.id for e in got] == [e.id for e in select_entries(entries, counts={"val": 3, "train": 10},
                                                               max_faces=3000, seed=0)]
    assert [e.id for e in got] != [e.id for e in select_entries(entries, counts={"train": 10, "val": 3},
                                                               max_faces=3000, seed=1)]
    everything = select_entries(entries, counts={"val": None})
    assert len(everything) == 10 and {e.split for e in everything} == {"val"}  # train left out
    with pytest.raises(CorpusError, match="23 train meshes asked for; the manifests have 22 with at most 3000"):
        select_entries(entries, counts={"train": 23}, max_faces=3000)


def test_pfs_data_subset_command(tmp_path):
    from typer.testing import CliRunner

    from pfs_cli.cli import app

    man = _manifest_of(tmp_path, "aa", 12, lambda k: "train" if k < 8 else "val")
    out = tmp_path / "sub" / "aa.json"
    res = CliRunner().invoke(app, ["data", "subset", str(man), "--count", "train=3", "--count", "val=all",
                                   "--seed", "2", "--out", str(out)])
    assert res.exit_code == 0, res.output
    sub = load_manifest(out)
    assert sub.corpus == "aa" and sub.counts() == {"train": 3, "val": 4, "novel": 0} and sub.seed == 2
    ids = tmp_path / "x.ids"
    ids.write_text("aa-9\naa-nope\n")
    for args, msg in ((["--ids", str(ids)], "not in the manifests"), (["--count", "train=0"], "SPLIT=N"),
                      ([], "either --ids"), (["--count", "test=3"], "SPLIT=N")):
        bad = CliRunner().invoke(app, ["data", "subset", str(man), "--out", str(tmp_path / "bad.json"), *args])
        assert bad.exit_code == 1 and msg in bad.output and "Traceback" not in bad.output
        assert not (tmp_path / "bad.json").exists()
