"""Tests of save_model / load_model (plant/model.py) and `launch.py export-model`."""
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import scipy.io as sio
import scipy.sparse as sp

from plant.model import ModelFormatError, ReflectorModel, build_model, load_model, save_model

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def model():
    return build_model("paper")


@pytest.fixture(scope="module")
def saved(model, tmp_path_factory):
    return save_model(model, tmp_path_factory.mktemp("model") / "paper")


@pytest.fixture
def copy(saved, tmp_path):
    dst = tmp_path / "m"
    shutil.copytree(saved, dst)
    return dst


def assert_same_model(a: ReflectorModel, b: ReflectorModel):
    """Exact equality of every field."""
    for f in a.__dataclass_fields__:
        va, vb = getattr(a, f), getattr(b, f)
        if sp.issparse(va):
            assert va.shape == vb.shape and (va != vb).nnz == 0, f
        elif isinstance(va, np.ndarray):
            assert va.shape == vb.shape and np.array_equal(va, vb), f
            assert va.dtype.kind == vb.dtype.kind, f
        elif f in ("K_sub", "M_sub"):
            assert len(va) == len(vb) and all((x != y).nnz == 0 for x, y in zip(va, vb)), f
        else:
            assert va == vb, f


def test_files_written(saved, model):
    names = {p.name for p in saved.iterdir()}
    expect = {"M.mtx", "K.mtx", "D.mtx", "Cobs.mtx", "model.json"}
    expect |= {f"{k}_sub{i}.mtx" for k in ("K", "M") for i in range(1, 7)}
    assert names == expect
    doc = json.loads((saved / "model.json").read_text())
    assert doc["format"] == "reflector-dmpc-model" and doc["version"] == 1
    assert doc["units"]["length"] == "m" and doc["u_bounds_v"] == [0.0, 150.0]
    assert len(doc["actuators"]) == 30 and doc["actuators"][0]["subsystem"] == 1
    assert len(doc["observations"]) == model.n_obs
    assert sio.mmread(saved / "D.mtx").shape == (model.n_dof, 30)
    assert sio.mmread(saved / "Cobs.mtx").shape == (model.n_obs, model.n_dof)


def test_round_trip_exact(saved, model, tmp_path):
    back = load_model(saved)
    assert_same_model(model, back)
    np.testing.assert_array_equal((back.C != model.C).nnz, 0)
    # and a second round trip writes identical files
    again = save_model(back, tmp_path / "again")
    for p in saved.iterdir():
        assert (again / p.name).read_bytes() == p.read_bytes(), p.name


def _rewrite_json(d: Path, edit):
    doc = json.loads((d / "model.json").read_text())
    edit(doc)
    (d / "model.json").write_text(json.dumps(doc))


def _rewrite_mtx(d: Path, name: str, edit):
    A = sio.mmread(d / name)
    A = edit(sp.lil_matrix(A) if sp.issparse(A) else A)
    sio.mmwrite(d / name, sp.coo_matrix(A))


def test_missing_directory_and_files(copy, tmp_path):
    with pytest.raises(ModelFormatError, match="not a directory"):
        load_model(tmp_path / "nothing")
    (copy / "K.mtx").unlink()
    with pytest.raises(ModelFormatError, match=r"K\.mtx: missing file"):
        load_model(copy)
    (copy / "model.json").unlink()
    with pytest.raises(ModelFormatError, match=r"model\.json: missing file"):
        load_model(copy)


def test_bad_json(copy):
    (copy / "model.json").write_text("{ not json")
    with pytest.raises(ModelFormatError, match=r"model\.json: not valid JSON"):
        load_model(copy)


@pytest.mark.parametrize(
    "edit, words",
    [
        (lambda d: d.pop("rayleigh"), ["model.json", "rayleigh", "missing key"]),
        (lambda d: d.update(version=99), ["model.json", "version", "unsupported"]),
        (lambda d: d.update(format="other"), ["model.json", "format"]),
        (lambda d: d.update(n_dof=-3), ["model.json", "n_dof", "positive integer"]),
        (lambda d: d["actuators"][3].update(nodes=[5, 10**6]), ["actuators[].nodes", "out of range"]),
        (lambda d: d["actuators"][3].update(subsystem=7), ["actuators[].subsystem", "out of range"]),
        (lambda d: d["observations"][0].update(dof=d["observations"][0]["dof"] + 1), ["observation 0", "w DOF"]),
        (lambda d: d["observations"].pop(), ["observations", "n_obs"]),
        (lambda d: d["triangles"][0].__setitem__(0, -1), ["triangles", "out of range"]),
        (lambda d: d["nodes"][0].__setitem__(0, None), ["nodes"]),
        (lambda d: d["rayleigh"].update(gamma="x"), ["rayleigh.gamma", "finite number"]),
        (lambda d: d.update(u_bounds_v=[150, 0]), ["u_bounds_v", "exceed"]),
        (lambda d: d.update(levels=[[[1, 2], [3, 4], [5, 6]]]), ["levels", "single group"]),
        (lambda d: d["dofs"]["kind"].__setitem__(0, 5), ["dofs.kind", "out of range"]),
    ],
)
def test_inconsistent_json(copy, edit, words):
    _rewrite_json(copy, edit)
    with pytest.raises(ModelFormatError) as exc:
        load_model(copy)
    msg = str(exc.value)
    for w in words:
        assert w in msg, msg


def test_wrong_shape(copy, model):
    D = sio.mmread(copy / "D.mtx").toarray()[:, :29]
    sio.mmwrite(copy / "D.mtx", sp.coo_matrix(D))
    with pytest.raises(ModelFormatError, match=rf"D\.mtx: shape \({model.n_dof}, 29\), expected \({model.n_dof}, 30\)"):
        load_model(copy)


def test_nan(copy):
    D = sio.mmread(copy / "D.mtx").toarray()
    D[np.flatnonzero(D[:, 0])[0], 0] = np.nan
    sio.mmwrite(copy / "D.mtx", D)  # dense array format is read too
    with pytest.raises(ModelFormatError, match=r"D\.mtx: holds NaN"):
        load_model(copy)


def test_non_symmetric_K(copy):
    K = sio.mmread(copy / "K.mtx").tocsr()
    i, j = K[0].nonzero()[1][:2]
    K = K.tolil()
    K[0, j if j != 0 else i] *= 1.01
    sio.mmwrite(copy / "K.mtx", sp.coo_matrix(K))
    with pytest.raises(ModelFormatError, match=r"K\.mtx: matrix is not symmetric"):
        load_model(copy)


def test_sub_matrices_not_summing(copy):
    K1 = sio.mmread(copy / "K_sub1.mtx")
    sio.mmwrite(copy / "K_sub1.mtx", sp.coo_matrix(K1 * 1.001))
    with pytest.raises(ModelFormatError, match=r"K_sub1\.\.K_sub6\.mtx do not sum to K\.mtx"):
        load_model(copy)


def test_cobs_inconsistent(copy, model):
    C = sp.lil_matrix((model.n_obs, model.n_dof))
    C[0, 0] = 1.0
    sio.mmwrite(copy / "Cobs.mtx", sp.coo_matrix(C))
    with pytest.raises(ModelFormatError, match=r"Cobs\.mtx: does not pick"):
        load_model(copy)


def test_not_matrix_market(copy):
    (copy / "M_sub2.mtx").write_text("hello\n")
    with pytest.raises(ModelFormatError, match=r"M_sub2\.mtx: not a readable Matrix Market file"):
        load_model(copy)


def test_export_model_command(tmp_path, model):
    out = tmp_path / "exported"
    p = subprocess.run([sys.executable, "launch.py", "export-model", "--out", str(out)], cwd=ROOT,
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "2430 DOFs" in p.stdout and str(out) in p.stdout
    assert_same_model(model, load_model(out))


def test_build_is_deterministic(model):
    assert_same_model(model, build_model("paper"))
