"""The only way a trained policy is ever run: an ONNX file checked against its manifest and the
contract, executed by onnxruntime on one thread.

The file format is written by ``training/export.py``: input ``obs`` float32 ``[1, obs_dim]``
(or a symbolic batch with ``--dynamic-batch``); output ``action`` float32 ``[1, act_dim]`` for
continuous scenarios or int64 ``[1]`` (the argmax) for discrete ones, plus ``q_values`` float32
``[1, act_dim]`` for the DQN family. The contract constants live in ``metadata_props`` under the
keys of :func:`onboard.contract.metadata`. A sidecar ``<file>.manifest.json`` records the file's
sha256 and size; a model without it is refused unless the caller says ``allow_no_manifest=True``.

The file is read once, hashed, and the session built from those same bytes, so the model that is
checked is the model that runs (no window between hash and load). Loading ends with a
self-test: the model runs on every point of {-1, 0, 1}^obs_dim and is refused if any action (or
Q-value) is non-finite, or a move index is out of range.

Performance: a one-observation MLP costs ~1 µs of arithmetic; everything else is per-call
overhead. ``act`` copies the observation into a preallocated buffer bound through IO binding, and
onnxruntime writes into a preallocated output buffer. ``RunOptions`` and ``run_with_ort_values``
are avoided on purpose: both cost ~55 µs per call in onnxruntime 1.32 (an exception is raised and
caught inside on every call).
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import logging
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import onnxruntime as ort

from onboard import contract, contract_v2
from onboard.contract import ContractError, Scenario
from onboard.textio import read_bounded

log = logging.getLogger(__name__)

MANIFEST_SUFFIX = ".manifest.json"
MANIFEST_FORMAT = "kfrl-policy-manifest/1"
INPUT_NAME = "obs"
ACTION_NAME = "action"
Q_VALUES_NAME = "q_values"
#: Refuse absurd files before reading them into memory (an MLP policy is tens of kB).
MAX_MODEL_BYTES = 64 * 1024 * 1024
MAX_MANIFEST_BYTES = 1024 * 1024

# Metadata key -> the value this build of the contract requires.
_CONTRACT_FLOATS = {
    "kfrl.dt_s": contract.DT_S,
    "kfrl.v_max_m_s": contract.V_MAX_M_S,
    "kfrl.pos_scale_m": contract.POS_SCALE_M,
    "kfrl.vel_scale_m_s": contract.VEL_SCALE_M_S,
}


#: Contract v2's metadata a model must carry with exactly these values (floats compared as floats).
_V2_EXACT = {k: v for k, v in contract_v2.metadata("", "").items()
             if k not in ("kfrl.scenario", "kfrl.course", "kfrl.contract_version")}
_V2_FLOAT_KEYS = (*_CONTRACT_FLOATS, "kfrl.yaw_rate_max_deg_s", "kfrl.yaw_face_near_m")
#: What the daemon flies a v2 model as: 3D, continuous; the scenario's gates and start kinds are
#: not v2's (a v2 course mixes static and swinging gates), only its dims are used.
V2_SCENARIO = Scenario("3d", "dynamic", "random", "continuous")
#: Above this observation size the self-test's {-1, 0, 1}^n grid is too big (v2: 3^13 = 1.6 M).
_FULL_GRID_MAX_DIM = 8


class PolicyError(RuntimeError):
    """A model file was refused; the message names the file, the check, expected and found."""


def manifest_path_for(model_path: str | os.PathLike[str]) -> Path:
    """The sidecar manifest's path: ``policy.onnx`` -> ``policy.onnx.manifest.json``."""
    p = Path(model_path)
    return p.with_name(p.name + MANIFEST_SUFFIX)


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def build_manifest(
    model_bytes: bytes, file_name: str, metadata: Mapping[str, str], parity: Mapping[str, Any]
) -> dict[str, Any]:
    """The manifest for a model file (the export CLI writes this; tests use it to forge files)."""
    return {
        "format": MANIFEST_FORMAT,
        "file": file_name,
        "sha256": sha256_bytes(model_bytes),
        "size_bytes": len(model_bytes),
        "metadata": dict(metadata),
        "parity": dict(parity),
    }


def write_manifest(
    model_path: str | os.PathLike[str],
    metadata: Mapping[str, str],
    parity: Mapping[str, Any],
) -> Path:
    """Hash ``model_path`` and write its sidecar manifest; returns the manifest's path."""
    model_path = Path(model_path)
    data = model_path.read_bytes()
    out = manifest_path_for(model_path)
    manifest = build_manifest(data, model_path.name, metadata, parity)
    out.write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
    return out


def _load_manifest(path: Path, manifest: str | os.PathLike[str] | Mapping[str, Any] | None,
                   allow_no_manifest: bool) -> dict[str, Any] | None:
    if isinstance(manifest, Mapping):
        return dict(manifest)
    mpath = manifest_path_for(path) if manifest is None else Path(manifest)
    if not mpath.exists():
        if allow_no_manifest:
            log.warning("%s: no manifest at %s; integrity not verified (allow_no_manifest)",
                        path, mpath)
            return None
        raise PolicyError(
            f"{path}: manifest missing: expected {mpath} (pass allow_no_manifest=True to override)"
        )
    raw = read_bounded(mpath, MAX_MANIFEST_BYTES, "manifest", PolicyError)
    try:
        parsed = json.loads(raw)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise PolicyError(f"{path}: manifest {mpath} is not valid JSON: {e}") from None
    if not isinstance(parsed, dict):
        raise PolicyError(f"{path}: manifest {mpath}: expected a JSON object, "
                          f"found {type(parsed).__name__}")
    return parsed


def _check_integrity(path: Path, data: bytes, manifest: Mapping[str, Any]) -> str:
    digest = sha256_bytes(data)
    want_size = manifest.get("size_bytes")
    if want_size is not None and want_size != len(data):
        raise PolicyError(
            f"{path}: size mismatch: manifest says {want_size} bytes, file is {len(data)} bytes"
        )
    want_sha = manifest.get("sha256")
    if not isinstance(want_sha, str):
        raise PolicyError(f"{path}: manifest has no sha256 (found {want_sha!r})")
    if want_sha.lower() != digest:
        raise PolicyError(
            f"{path}: sha256 mismatch: manifest says {want_sha}, file is {digest}"
        )
    return digest


def _check_contract_v2(path: Path, meta: Mapping[str, str], expected: Scenario | None) -> None:
    """A kfrl-contract/2 model's metadata against ``onboard.contract_v2`` (the names and values
    ``contract_v2.metadata`` writes); a thesis scenario asked for is a mismatch."""
    if expected is not None:
        raise PolicyError(f"{path}: scenario mismatch: expected {expected.name!r}, found a "
                          f"{contract_v2.CONTRACT_VERSION} model ({meta.get('kfrl.scenario')!r})")
    for key, want in _V2_EXACT.items():
        found = meta.get(key)
        if key in _V2_FLOAT_KEYS:
            try:
                ok = found is not None and float(found) == float(want)
            except ValueError:
                ok = False
        else:
            ok = found == want
        if not ok:
            raise PolicyError(f"{path}: {contract_v2.CONTRACT_VERSION} metadata {key}: expected "
                              f"{want!r}, found {found!r}")


def _check_contract(
    path: Path, meta: Mapping[str, str], expected: Scenario | None
) -> Scenario:
    version = meta.get("kfrl.contract_version")
    if version == contract_v2.CONTRACT_VERSION:
        _check_contract_v2(path, meta, expected)
        return V2_SCENARIO
    if version != contract.CONTRACT_VERSION:
        raise PolicyError(
            f"{path}: contract version mismatch: expected {contract.CONTRACT_VERSION!r} "
            f"or {contract_v2.CONTRACT_VERSION!r}, found {version!r}"
        )
    for key, want in _CONTRACT_FLOATS.items():
        found = meta.get(key)
        try:
            ok = found is not None and float(found) == want
        except ValueError:
            ok = False
        if not ok:
            raise PolicyError(f"{path}: contract constant {key}: expected {want!r}, found {found!r}")
    name = meta.get("kfrl.scenario")
    try:
        scenario = Scenario.from_name(name or "")
    except ContractError:
        raise PolicyError(
            f"{path}: metadata kfrl.scenario: expected e.g. '3d-RSP_DG-continuous', found {name!r}"
        ) from None
    if expected is not None and scenario != expected:
        raise PolicyError(
            f"{path}: scenario mismatch: expected {expected.name!r}, found {scenario.name!r}"
        )
    for key, want in (("kfrl.obs_dim", scenario.obs_dim), ("kfrl.act_dim", scenario.act_dim)):
        if meta.get(key) != str(want):
            raise PolicyError(
                f"{path}: metadata {key}: scenario {scenario.name} needs {want}, "
                f"found {meta.get(key)!r}"
            )
    return scenario


def _dim_ok(found: Any, want: int, batch: bool) -> bool:
    # A symbolic (str/None) batch dimension is what --dynamic-batch exports; we bind batch 1.
    if batch:
        return found == 1 or found is None or isinstance(found, str)
    return found == want


def _check_tensor(path: Path, arg: Any, kind: str, want_type: str, want_shape: tuple[int, ...]):
    shape = list(arg.shape)
    shape_ok = len(shape) == len(want_shape) and all(
        _dim_ok(f, w, batch=(i == 0)) for i, (f, w) in enumerate(zip(shape, want_shape, strict=True))
    )
    if not shape_ok:
        raise PolicyError(
            f"{path}: {kind} {arg.name!r} shape: expected {list(want_shape)}, found {shape}"
        )
    if arg.type != want_type:
        raise PolicyError(f"{path}: {kind} {arg.name!r} dtype: expected {want_type}, found {arg.type}")


TRACKER_KINDS = ("cv", "pendulum_ekf")


def _json_table(path: Path, metadata: Mapping[str, str], key: str) -> dict[str, Any]:
    raw = metadata.get(key, "")
    if not raw:
        return {}
    try:
        table = json.loads(raw)
    except ValueError:
        raise PolicyError(f"{path}: metadata {key}: not valid JSON") from None
    if not isinstance(table, dict) or not all(
        isinstance(v, int | float | type(None)) and not isinstance(v, bool) for v in table.values()
    ):
        raise PolicyError(f"{path}: metadata {key}: expected a table of numbers")
    return table


def _check_tracker(
    path: Path, metadata: Mapping[str, str]
) -> tuple[str, dict[str, Any], dict[str, Any]]:
    """The estimator the policy was trained with (kind and settings); models exported before the
    kind was recorded were all trained on the CV tracker."""
    kind = metadata.get("kfrl.tracker_kind", "cv")
    if kind not in TRACKER_KINDS:
        raise PolicyError(
            f"{path}: tracker kind: expected one of {TRACKER_KINDS}, found {kind!r}"
        )
    return (
        kind,
        _json_table(path, metadata, "kfrl.tracker_config"),
        _json_table(path, metadata, "kfrl.pendulum_ekf_config"),
    )


def _self_test_points(n: int) -> itertools.chain[tuple[float, ...]] | itertools.product[tuple[float, ...]]:
    """{-1, 0, 1}^n up to ``_FULL_GRID_MAX_DIM``; above, the box's centre, its face centres
    (one component +-1) and its corners {-1, 1}^n."""
    if n <= _FULL_GRID_MAX_DIM:
        return itertools.product((-1.0, 0.0, 1.0), repeat=n)
    faces = (tuple(v if j == i else 0.0 for j in range(n)) for i in range(n) for v in (-1.0, 1.0))
    return itertools.chain([(0.0,) * n], faces, itertools.product((-1.0, 1.0), repeat=n))


def _grid_name(n: int) -> str:
    return (f"{{-1, 0, 1}}^{n}" if n <= _FULL_GRID_MAX_DIM
            else f"the centre, face centres and corners of [-1, 1]^{n}")


class OnnxPolicy:
    """An exported policy, verified and ready to run.

    ``act`` is not thread-safe (it reuses its buffers); the daemon calls it from one task.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        manifest: str | os.PathLike[str] | Mapping[str, Any] | None = None,
        expected_scenario: Scenario | str | None = None,
        *,
        allow_no_manifest: bool = False,
    ) -> None:
        self.path = Path(path)
        if isinstance(expected_scenario, str):
            try:
                expected_scenario = Scenario.from_name(expected_scenario)
            except ContractError as e:
                raise PolicyError(f"{self.path}: expected_scenario: {e}") from None
        data = read_bounded(self.path, MAX_MODEL_BYTES, "model file", PolicyError)
        self.manifest = _load_manifest(self.path, manifest, allow_no_manifest)
        if self.manifest is not None:
            self.sha256 = _check_integrity(self.path, data, self.manifest)
        else:
            self.sha256 = sha256_bytes(data)

        opts = ort.SessionOptions()
        opts.intra_op_num_threads = 1
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3  # ORT's own warnings would only duplicate our errors
        try:
            self._session = ort.InferenceSession(
                data, sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as e:  # ORT raises several private exception types for bad files
            raise PolicyError(f"{self.path}: not a loadable ONNX model: {e}") from None

        self.metadata: dict[str, str] = dict(self._session.get_modelmeta().custom_metadata_map)
        self.scenario = _check_contract(self.path, self.metadata, expected_scenario)
        self.contract_version = self.metadata["kfrl.contract_version"]
        self.v2 = self.contract_version == contract_v2.CONTRACT_VERSION
        # v1: the thesis scenario's name; v2: what it was trained on, e.g. 3d-random_course-...
        self.scenario_name = self.metadata["kfrl.scenario"] if self.v2 else self.scenario.name
        self.obs_dim = contract_v2.OBS_DIM if self.v2 else self.scenario.obs_dim
        self.act_dim = contract_v2.ACT_DIM if self.v2 else self.scenario.act_dim
        self.discrete = self.scenario.actions == "discrete"
        self.tracker_kind, self.tracker_settings, self.ekf_settings = _check_tracker(
            self.path, self.metadata
        )
        self._check_signature()
        self._bind()
        self._self_test()
        log.info("loaded policy %s (%s, sha256 %s)", self.path, self.scenario_name,
                 self.sha256[:12])

    def _check_signature(self) -> None:
        inputs = self._session.get_inputs()
        if [i.name for i in inputs] != [INPUT_NAME]:
            raise PolicyError(
                f"{self.path}: inputs: expected [{INPUT_NAME!r}], found {[i.name for i in inputs]}"
            )
        _check_tensor(self.path, inputs[0], "input", "tensor(float)", (1, self.obs_dim))
        outputs = {o.name: o for o in self._session.get_outputs()}
        if ACTION_NAME not in outputs:
            raise PolicyError(
                f"{self.path}: outputs: expected {ACTION_NAME!r}, found {sorted(outputs)}"
            )
        if self.discrete:
            _check_tensor(self.path, outputs[ACTION_NAME], "output", "tensor(int64)", (1,))
        else:
            _check_tensor(self.path, outputs[ACTION_NAME], "output", "tensor(float)",
                          (1, self.act_dim))
        extra = set(outputs) - {ACTION_NAME, Q_VALUES_NAME}
        if extra:
            raise PolicyError(f"{self.path}: outputs: unexpected {sorted(extra)}")
        if Q_VALUES_NAME in outputs:
            _check_tensor(self.path, outputs[Q_VALUES_NAME], "output", "tensor(float)",
                          (1, self.act_dim))
        self.output_names = tuple(o.name for o in self._session.get_outputs())

    def _bind(self) -> None:
        self._obs = np.zeros((1, self.obs_dim), dtype=np.float32)
        self._obs_shape = (self.obs_dim,)
        if self.discrete:
            self._action = np.zeros((1,), dtype=np.int64)
        else:
            self._action = np.zeros((1, self.act_dim), dtype=np.float32)
        self._io = self._session.io_binding()
        self._io.bind_input(INPUT_NAME, "cpu", 0, np.float32, self._obs.shape,
                            self._obs.ctypes.data)
        self._io.bind_output(ACTION_NAME, "cpu", 0, self._action.dtype, self._action.shape,
                             self._action.ctypes.data)
        if Q_VALUES_NAME in self.output_names:
            self.q_values = np.zeros((1, self.act_dim), dtype=np.float32)
            self._io.bind_output(Q_VALUES_NAME, "cpu", 0, np.float32, self.q_values.shape,
                                 self.q_values.ctypes.data)
        # The public wrapper does WebGPU graph-capture bookkeeping on every call (~0.3 µs of
        # ~6); the C binding underneath is what it ends up calling. Fall back to the public API
        # if a future onnxruntime renames the private attributes.
        c_sess = getattr(self._session, "_sess", None)
        c_io = getattr(self._io, "_iobinding", None)
        if c_io is not None and callable(getattr(c_sess, "run_with_iobinding", None)):
            self._run = functools.partial(c_sess.run_with_iobinding, c_io, None)
        else:
            self._run = functools.partial(self._session.run_with_iobinding, self._io)
        self._obs_row = self._obs[0]
        # A 0-d index of a (1,) array would be a copy, not a view: keep the array for discrete.
        self._action_row = self._action if self.discrete else self._action[0]

    def _self_test(self) -> None:
        """Run the model on every point of {-1, 0, 1}^obs_dim, the centre, edges and corners of
        the contract's observation box (243 runs for obs_dim 5, a few ms; for v2's 13 the centre,
        the 26 face centres and the 8192 corners, ``_self_test_points``). A non-finite action
        or Q-value, or a move index out of range, anywhere refuses the model at load: ``--check``
        finds it on the ground instead of the safety layer in the air (F10 stays the backstop
        for inputs in between). The runs double as the warm-up: the first call allocates ORT's
        arena, which must never happen in flight."""
        has_q = Q_VALUES_NAME in self.output_names
        for point in _self_test_points(self.obs_dim):
            self._obs_row[:] = point
            self._run()
            bad = ""
            if self.discrete:
                move = int(self._action_row[0])
                if not 0 <= move < self.act_dim:
                    bad = f"move index {move} (expected 0..{self.act_dim - 1})"
            elif not np.all(np.isfinite(self._action_row)):
                bad = f"non-finite action {self._action_row.tolist()}"
            if not bad and has_q and not np.all(np.isfinite(self.q_values)):
                bad = f"non-finite Q-values {self.q_values[0].tolist()}"
            if bad:
                raise PolicyError(f"{self.path}: self-test: {bad} for observation "
                                  f"{list(point)} (the model is run on {_grid_name(self.obs_dim)} "
                                  "at load)")

    def act(self, obs: np.ndarray) -> np.ndarray | int:
        """One contract observation (obs_dim,) -> continuous: a float32 (act_dim,) array (a fresh
        copy: the caller may keep it); discrete: the move index as an int. Raises PolicyError on
        a wrong shape; values are not checked here (the safety layer owns NaN handling)."""
        # The explicit shape check matters: numpy would silently broadcast a (1,) array.
        if getattr(obs, "shape", None) != self._obs_shape:
            obs = np.asarray(obs)
            if obs.shape != self._obs_shape:
                self._bad_obs(obs)
        # Copying into the bound buffer converts float64 to float32 without allocating.
        try:
            np.copyto(self._obs_row, obs, casting="same_kind")
        except (ValueError, TypeError):
            self._bad_obs(np.asarray(obs))
        self._run()
        if self.discrete:
            return int(self._action_row[0])
        return self._action_row.copy()

    def _bad_obs(self, obs: np.ndarray) -> None:
        raise PolicyError(
            f"{self.path}: observation: expected a numeric array of shape {self._obs_shape}, "
            f"found shape {obs.shape} dtype {obs.dtype}"
        )

    def __repr__(self) -> str:
        return f"OnnxPolicy({str(self.path)!r}, scenario={self.scenario_name!r})"
