"""The released BLUE gate → ONNX: outputs match an independent numpy computation from the raw checkpoint bytes;
tampered files, wrong checksums and disallowed globals are refused; state-dict export round-trips."""

from __future__ import annotations

import fractions
import json
import pickle
import shutil
import zipfile

import numpy as np
import pytest

from bluevla.service.cli import main

RELEASE = "blue_release/blue_simlingo_gate.pt"


class _StateDict(dict):
    """torch attaches `_metadata` to a state dict: a plain dict cannot take attributes."""


class _RawCheckpointReader(pickle.Unpickler):
    """Reads the checkpoint's tensors without torch: every global maps to a stub, storages to raw zip bytes.

    Only the four names a torch zip of float tensors uses are known; anything else raises (test-local, one file).
    """

    def __init__(self, archive: zipfile.ZipFile, prefix: str, data: bytes):
        import io

        super().__init__(io.BytesIO(data))
        self.archive, self.prefix = archive, prefix

    def find_class(self, module: str, name: str):
        stubs = {
            ("collections", "OrderedDict"): _StateDict,
            ("torch", "FloatStorage"): "float32",
            ("torch._utils", "_rebuild_tensor_v2"): self._tensor,
            ("numpy.core.multiarray", "scalar"): lambda dtype, raw: np.frombuffer(raw, dtype=dtype)[0],
            ("numpy", "dtype"): lambda name, *_: np.dtype(name),
            ("_codecs", "encode"): lambda text, encoding: text.encode(encoding),
        }
        if (module, name) not in stubs:
            raise pickle.UnpicklingError(f"unexpected global {module}.{name}")
        return stubs[(module, name)]

    def persistent_load(self, pid):
        _kind, dtype, key, _location, _numel = pid
        return np.frombuffer(self.archive.read(f"{self.prefix}/data/{key}"), dtype=np.dtype(dtype).newbyteorder("<"))

    @staticmethod
    def _tensor(storage, offset, size, stride, *_):
        return np.lib.stride_tricks.as_strided(
            storage[offset:], shape=size, strides=[s * storage.itemsize for s in stride]
        ).copy()


def raw_weights(path) -> dict[str, np.ndarray]:
    with zipfile.ZipFile(path) as archive:
        pkl = next(n for n in archive.namelist() if n.endswith("/data.pkl"))
        prefix = pkl[: -len("/data.pkl")]
        return _RawCheckpointReader(archive, prefix, archive.read(pkl)).load()["state_dict"]


def numpy_gate(weights: dict[str, np.ndarray], x: np.ndarray) -> np.ndarray:
    """Linear → ReLU → (dropout off) → Linear → sigmoid in float64."""
    h = np.maximum(x @ weights["classifier.0.weight"].T.astype(np.float64) + weights["classifier.0.bias"], 0.0)
    z = h @ weights["classifier.3.weight"].T.astype(np.float64) + weights["classifier.3.bias"]
    return 1.0 / (1.0 + np.exp(-z[:, 0]))


@pytest.fixture(scope="session")
def imported_gate(shared_data, tmp_path_factory):
    out = tmp_path_factory.mktemp("blue_gate") / "blue.onnx"
    assert main(["gate", "import-blue", str(shared_data / RELEASE), "--out", str(out)]) == 0
    return out


def test_imported_gate_matches_independent_numpy(imported_gate, shared_data):
    import onnxruntime as ort

    weights = raw_weights(shared_data / RELEASE)
    assert weights["classifier.0.weight"].shape == (128, 896) and weights["classifier.3.bias"].shape == (1,)
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.standard_normal((256, 896)), 5 * rng.standard_normal((64, 896))]).astype(np.float32)
    session = ort.InferenceSession(str(imported_gate), providers=["CPUExecutionProvider"])
    got = session.run(["prob"], {"hidden": x})[0]
    want = numpy_gate(weights, x.astype(np.float64))
    assert got.shape == (320,)
    assert np.max(np.abs(got - want)) <= 1e-5
    assert 0.05 < want.std()  # the comparison is not between two constants
    decided = want >= 0.66
    assert np.array_equal((got >= 0.66)[np.abs(want - 0.66) > 1e-5], decided[np.abs(want - 0.66) > 1e-5])
    assert session.run(["prob"], {"hidden": x[:1]})[0].shape == (1,)  # dynamic batch


def test_metadata_records_source_as_plain_json(imported_gate, shared_data):
    from bluevla.models.gate import load_onnx_gate

    meta = json.loads(imported_gate.with_suffix(".json").read_text())
    source = meta["source"]
    assert source["checkpoint"].endswith("blue_simlingo_gate.pt")
    assert source["checkpoint_sha256"] == (shared_data / "blue_release/SHA256SUMS").read_text().split()[0]
    assert len(source["verified_by"]) == 2  # SHA256SUMS and the release JSON
    assert source["config"]["hidden_dim"] == 128 and source["config"]["weight_decay"] == 0.05
    assert isinstance(source["metrics"]["auc_roc"], float) and 0.5 < source["metrics"]["auc_roc"] < 1.0
    assert meta["threshold"] == 0.66 and meta["hidden_size"] == 896
    gate = load_onnx_gate(imported_gate)
    assert gate.threshold == 0.66 and gate.sha256 == meta["sha256"] and gate.hidden_size == 896


def _copy_release(shared_data, tmp_path):
    for name in ("blue_simlingo_gate.pt", "blue_simlingo_gate.json", "SHA256SUMS"):
        shutil.copy(shared_data / "blue_release" / name, tmp_path / name)
        (tmp_path / name).chmod(0o644)
    return tmp_path / "blue_simlingo_gate.pt"


def test_tampered_checkpoint_is_refused(shared_data, tmp_path):
    from bluevla.models.toolkit.gate_import import import_blue

    pt = _copy_release(shared_data, tmp_path)
    blob = bytearray(pt.read_bytes())
    blob[len(blob) // 2] ^= 0xFF  # one flipped byte inside the weights
    pt.write_bytes(bytes(blob))
    out = tmp_path / "out" / "gate.onnx"
    with pytest.raises(ValueError, match="blue_simlingo_gate.pt.*SHA256SUMS"):
        import_blue(pt, out)
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_wrong_checksum_file_is_refused_and_cli_exits_2(shared_data, tmp_path, capsys):
    pt = _copy_release(shared_data, tmp_path)
    (tmp_path / "blue_simlingo_gate.json").unlink()
    (tmp_path / "SHA256SUMS").write_text("0" * 64 + "  blue_simlingo_gate.pt\n")
    assert main(["gate", "import-blue", str(pt), "--out", str(tmp_path / "g.onnx")]) == 2
    err = capsys.readouterr().err
    assert "blue_simlingo_gate.pt" in err and "SHA256SUMS" in err and len(err.strip().splitlines()) == 1
    # The release JSON alone is checked too.
    (tmp_path / "SHA256SUMS").unlink()
    (tmp_path / "blue_simlingo_gate.json").write_text(json.dumps({"sha256": "ab" * 32}))
    from bluevla.models.toolkit.gate_import import load_blue_checkpoint

    with pytest.raises(ValueError, match="blue_simlingo_gate.json"):
        load_blue_checkpoint(pt)


@pytest.mark.parametrize("bad_metric", [np.float32(0.5), fractions.Fraction(1, 3)], ids=["float32", "fraction"])
def test_disallowed_global_is_refused(shared_data, tmp_path, bad_metric):
    import torch

    from bluevla.models.toolkit.gate_import import load_blue_checkpoint

    good = load_blue_checkpoint(shared_data / RELEASE)
    path = tmp_path / "evil_gate.pt"
    torch.save({"state_dict": good.state_dict, "config": good.config, "metrics": {"auc_roc": bad_metric}}, path)
    with pytest.raises(ValueError, match=r"evil_gate\.pt: refused by weights_only.*(Float32DType|Fraction)"):
        load_blue_checkpoint(path)


def test_state_dict_export_round_trips(tmp_path):
    import torch
    from safetensors.torch import save_file

    from bluevla.models.gate import load_onnx_gate
    from bluevla.models.toolkit.gate_export import GateMLP

    torch.manual_seed(3)
    module = GateMLP(input_dim=32, hidden_dim=8).eval()
    save_file(module.state_dict(), str(tmp_path / "gate.safetensors"))
    out = tmp_path / "exported.onnx"
    assert main(["gate", "export", str(tmp_path / "gate.safetensors"), "--out", str(out), "--threshold", "0.4"]) == 0
    gate = load_onnx_gate(out)
    x = np.random.default_rng(0).standard_normal((16, 32)).astype(np.float32)
    with torch.no_grad():
        want = module(torch.from_numpy(x)).numpy()
    assert gate.hidden_size == 32 and gate.threshold == 0.4
    assert np.max(np.abs(gate.probabilities(x) - want)) <= 1e-5
    torch.save({"wrong.weight": torch.zeros(2)}, tmp_path / "bad.pt")
    assert main(["gate", "export", str(tmp_path / "bad.pt"), "--out", str(tmp_path / "x.onnx")]) == 2


def test_calibrate_recomputes_probabilities_through_a_gate(imported_gate, tmp_path):
    from bluevla.models.features import FeatureRecorder
    from bluevla.models.gate import load_onnx_gate
    from bluevla.models.toolkit.gate_calibrate import load_scores

    gate = load_onnx_gate(imported_gate)
    hidden = 3 * np.random.default_rng(4).standard_normal((50, 896)).astype(np.float32)
    with FeatureRecorder(tmp_path / "feat", shard_rows=16) as recorder:
        for h in hidden:
            recorder.write(h, {"gate_prob": 0.0})  # recorded p deliberately wrong: --gate must not read it
    recomputed = load_scores(tmp_path / "feat", gate=imported_gate)
    np.testing.assert_allclose(recomputed, gate.probabilities(hidden), atol=1e-7)
    out = tmp_path / "cal.json"
    assert main(["gate", "calibrate", "--features", str(tmp_path / "feat"), "--gate", str(imported_gate),
                 "--target-ratio", "0.2", "--json", str(out)]) == 0
    assert abs(json.loads(out.read_text())["achieved_ratio"] - 0.2) <= 1 / 50
