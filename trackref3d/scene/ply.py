"""INRIA 3D Gaussian Splatting ``.ply`` files.

Source convention (graphdeco-inria/gaussian-splatting ``save_ply``), one ``vertex`` element:
``x y z`` centre; ``nx ny nz`` unused normals; ``f_dc_0..2`` SH DC per RGB channel;
``f_rest_0..(3*(K-1)-1)`` the higher SH coefficients **channel-major** (all of R's, then G's,
then B's); ``opacity`` pre-sigmoid logit; ``scale_0..2`` log standard deviations;
``rot_0..3`` quaternion ``(w, x, y, z)``, not necessarily normalised. World coordinates are
those of the reconstruction (COLMAP's for INRIA training), so the cloud needs no axis change.

Reading normalises the quaternions (3DGS normalises them in the forward pass, so the norm
carries no information) and rejects NaN/inf values and zero quaternions. Writing produces
binary little-endian float32 in the standard order, with zero normals; reading what was
written gives back a bitwise-identical :class:`GaussianCloud`.
"""

from __future__ import annotations

import numpy as np
import torch

from trackref3d import storage
from trackref3d.errors import SceneFormatError
from trackref3d.scene.gaussians import GaussianCloud, sh_degree_from_coefficients

_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}

_MAX_HEADER_BYTES = 1 << 20


def _parse_header(data: bytes, where: str) -> tuple[str, list[tuple[str, int, list[tuple[str, str]]]], int]:
    """Return (format, elements [(name, count, [(prop, dtype)])], offset of the body)."""
    if not data.startswith(b"ply"):
        raise SceneFormatError(where, "not a PLY file (does not start with 'ply')")
    end = data.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if end < 0:
        raise SceneFormatError(where, "PLY header has no 'end_header' line (file truncated or not PLY)")
    nl = data.find(b"\n", end)
    if nl < 0:
        raise SceneFormatError(where, "PLY header is not terminated by a newline")
    body = nl + 1
    try:
        lines = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError as exc:
        raise SceneFormatError(where, "PLY header is not ASCII") from exc
    fmt = None
    elements: list[tuple[str, int, list[tuple[str, str]]]] = []
    for lineno, raw in enumerate(lines[1:], start=2):
        parts = raw.split()
        if not parts or parts[0] in ("comment", "obj_info"):
            continue
        key = parts[0]
        if key == "format":
            if len(parts) < 2 or parts[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise SceneFormatError(where, f"header line {lineno}: unsupported PLY format {raw!r}")
            fmt = parts[1]
        elif key == "element":
            if len(parts) != 3 or not parts[2].isdigit():
                raise SceneFormatError(where, f"header line {lineno}: malformed element line {raw!r}")
            elements.append((parts[1], int(parts[2]), []))
        elif key == "property":
            if not elements:
                raise SceneFormatError(where, f"header line {lineno}: property before any element")
            if len(parts) >= 2 and parts[1] == "list":
                if elements[-1][0] == "vertex":
                    raise SceneFormatError(where, f"header line {lineno}: list property in 'vertex' is not a 3DGS layout")
                elements[-1][2].append((parts[-1], "list"))
                continue
            if len(parts) != 3 or parts[1] not in _PLY_TYPES:
                raise SceneFormatError(where, f"header line {lineno}: unsupported property {raw!r}")
            elements[-1][2].append((parts[2], _PLY_TYPES[parts[1]]))
        else:
            raise SceneFormatError(where, f"header line {lineno}: unexpected keyword {key!r}")
    if fmt is None:
        raise SceneFormatError(where, "PLY header has no 'format' line")
    return fmt, elements, body


def _required_properties(names: list[str], where: str) -> tuple[int, list[str]]:
    """Check the 3DGS property set; return (number of f_rest per channel, missing list)."""
    base = [
        "x",
        "y",
        "z",
        "f_dc_0",
        "f_dc_1",
        "f_dc_2",
        "opacity",
        "scale_0",
        "scale_1",
        "scale_2",
        "rot_0",
        "rot_1",
        "rot_2",
        "rot_3",
    ]
    present = set(names)
    missing = [n for n in base if n not in present]
    if missing:
        raise SceneFormatError(where, f"not a 3D Gaussian Splatting PLY: missing vertex properties {', '.join(missing)}")
    rest = sorted((n for n in names if n.startswith("f_rest_")), key=lambda n: int(n[7:]) if n[7:].isdigit() else -1)
    for i, n in enumerate(rest):
        if n != f"f_rest_{i}":
            raise SceneFormatError(where, f"f_rest properties are not numbered 0..{len(rest) - 1} (found {n!r})")
    if len(rest) % 3:
        raise SceneFormatError(where, f"{len(rest)} f_rest properties is not a multiple of 3 channels")
    per_channel = len(rest) // 3
    try:
        sh_degree_from_coefficients(per_channel + 1)
    except ValueError as exc:
        raise SceneFormatError(where, f"{len(rest)} f_rest properties: {exc}") from exc
    return per_channel, missing


def _invalid_values(groups: list[tuple[str, np.ndarray]]) -> str | None:
    """What makes these per-Gaussian arrays unusable (NaN/inf values, or a zero quaternion in
    the group named ``rot``), or None. Shared by the reader and the writer so that whatever
    is written can be read back."""
    for label, arr in groups:
        bad = ~np.isfinite(arr.reshape(len(arr), -1))
        if bad.any():
            rows = np.nonzero(bad.any(axis=1))[0]
            return f"{len(rows)} Gaussians have NaN or infinite '{label}' values (first: vertex {int(rows[0])})"
    quats = dict(groups)["rot"]
    zero = np.linalg.norm(quats.astype(np.float64), axis=1) < 1e-12
    if zero.any():
        rows = np.nonzero(zero)[0]
        return f"{len(rows)} Gaussians have a zero quaternion rot_0..3 (first: vertex {int(rows[0])})"
    return None


def parse_ply(data: bytes, where: str = "<bytes>") -> GaussianCloud:
    """Parse the bytes of an INRIA 3DGS ``.ply``; ``where`` names the source in errors."""
    fmt, elements, body = _parse_header(data, where)
    names_in_order = [e[0] for e in elements]
    if "vertex" not in names_in_order:
        raise SceneFormatError(where, "PLY has no 'vertex' element")
    if names_in_order[0] != "vertex":
        # Elements before 'vertex' would have to be skipped; 3DGS files never have them.
        raise SceneFormatError(where, f"'vertex' must be the first PLY element, found {names_in_order}")
    _, count, props = elements[0]
    names = [p[0] for p in props]
    if len(set(names)) != len(names):
        raise SceneFormatError(where, "PLY vertex element declares a property twice")
    per_channel, _ = _required_properties(names, where)
    if count == 0:
        raise SceneFormatError(where, "PLY declares 0 Gaussians")

    if fmt == "ascii":
        text = data[body:].decode("ascii", errors="replace").split()
        need = count * len(props)
        if len(text) < need:
            raise SceneFormatError(
                where, f"truncated: {count} vertices x {len(props)} values need {need} numbers, found {len(text)}"
            )
        try:
            values = np.asarray(text[:need], dtype=np.float64).reshape(count, len(props))
        except ValueError as exc:
            raise SceneFormatError(where, f"non-numeric value in ASCII PLY body ({exc})") from exc
        columns = {n: values[:, i] for i, n in enumerate(names)}
    else:
        endian = "<" if fmt == "binary_little_endian" else ">"
        dtype = np.dtype([(n, endian + t) for n, t in props])
        need = count * dtype.itemsize
        have = len(data) - body
        if have < need:
            raise SceneFormatError(
                where,
                f"truncated: header declares {count} vertices x {dtype.itemsize} bytes = {need} bytes, body has {have}",
            )
        rec = np.frombuffer(data, dtype=dtype, count=count, offset=body)
        columns = {n: rec[n] for n in names}

    def stack(keys: list[str]) -> np.ndarray:
        return np.stack([np.asarray(columns[k], dtype=np.float32) for k in keys], axis=1)

    means = stack(["x", "y", "z"])
    dc = stack(["f_dc_0", "f_dc_1", "f_dc_2"])
    rest = stack([f"f_rest_{i}" for i in range(3 * per_channel)]) if per_channel else np.zeros((count, 0), np.float32)
    opacity = np.asarray(columns["opacity"], dtype=np.float32)
    log_scales = stack(["scale_0", "scale_1", "scale_2"])
    quats = stack(["rot_0", "rot_1", "rot_2", "rot_3"])

    problem = _invalid_values(
        [("x/y/z", means), ("f_dc", dc), ("f_rest", rest), ("opacity", opacity), ("scale", log_scales), ("rot", quats)]
    )
    if problem:
        raise SceneFormatError(where, problem)
    norms = np.linalg.norm(quats.astype(np.float64), axis=1)
    # Normalise, but leave quaternions that are already unit to float32 precision untouched:
    # re-normalising a unit float32 quaternion flips low bits, and write -> read must be exact.
    renorm = np.abs(norms - 1.0) > 4e-7
    quats = quats.copy()
    quats[renorm] = (quats[renorm] / norms[renorm, None]).astype(np.float32)

    # channel-major f_rest (N, 3 * (K-1)) -> (N, K-1, 3)
    rest = rest.reshape(count, 3, per_channel).transpose(0, 2, 1)
    sh = np.concatenate([dc[:, None, :], rest], axis=1)
    return GaussianCloud(
        means=torch.from_numpy(np.ascontiguousarray(means)),
        quats=torch.from_numpy(np.ascontiguousarray(quats)),
        log_scales=torch.from_numpy(np.ascontiguousarray(log_scales)),
        opacity_logits=torch.from_numpy(np.ascontiguousarray(opacity)),
        sh=torch.from_numpy(np.ascontiguousarray(sh)),
    )


def is_gaussian_ply(uri: str) -> bool:
    """Whether a ``.ply`` declares any 3DGS-specific property (``f_dc_*``, ``opacity``,
    ``scale_*``, ``rot_*``), from its header alone. False for plain point clouds (x y z plus
    colours or normals, e.g. nerfstudio's ``sparse_pc.ply``); a file that claims some 3DGS
    properties but is malformed is True, so that reading it reports the problem."""
    head = storage.read_head(uri, _MAX_HEADER_BYTES)
    if not head.startswith(b"ply"):
        return False
    try:
        _, elements, _ = _parse_header(head, str(uri))
    except SceneFormatError:
        return True  # a PLY whose header is broken: let read_ply say what is wrong
    props = {name for element, _, props in elements if element == "vertex" for name, _ in props}
    return any(p in props for p in ("f_dc_0", "opacity", "scale_0", "rot_0"))


def read_ply(uri: str) -> GaussianCloud:
    """Read an INRIA 3DGS ``.ply`` from any storage URI."""
    return parse_ply(storage.read_bytes(uri), where=str(uri))


def ply_bytes(cloud: GaussianCloud) -> bytes:
    """Encode as binary little-endian INRIA 3DGS ``.ply`` (float32, standard property order).

    Raises ValueError, before anything is written, for a cloud :func:`parse_ply` would reject:
    no Gaussians, inconsistent shapes (fields reassigned after construction), NaN/inf values
    or zero quaternions.
    """
    GaussianCloud(*cloud._tensors())  # re-checks the shapes
    n = len(cloud)
    if n == 0:
        raise ValueError("cannot write a 3DGS .ply with 0 Gaussians (readers reject it)")
    k = cloud.sh.shape[1]
    names = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"]
    names += [f"f_rest_{i}" for i in range(3 * (k - 1))]
    names += ["opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]

    def f32(t: torch.Tensor) -> np.ndarray:
        return t.detach().cpu().to(torch.float32).numpy()

    sh = f32(cloud.sh)
    groups = [
        ("x/y/z", f32(cloud.means)),
        ("f_dc", sh[:, 0, :]),
        ("f_rest", sh[:, 1:, :].transpose(0, 2, 1).reshape(n, -1)),  # back to channel-major
        ("opacity", f32(cloud.opacity_logits)[:, None]),
        ("scale", f32(cloud.log_scales)),
        ("rot", f32(cloud.quats)),
    ]
    problem = _invalid_values(groups)
    if problem:
        raise ValueError(f"cannot write a 3DGS .ply: {problem}")
    cols = [groups[0][1], np.zeros((n, 3), np.float32)] + [arr for _, arr in groups[1:]]  # zero normals after x y z
    body = np.ascontiguousarray(np.concatenate(cols, axis=1), dtype="<f4")
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property float {name}" for name in names]
    header += ["end_header"]
    return ("\n".join(header) + "\n").encode("ascii") + body.tobytes()


def write_ply(uri: str, cloud: GaussianCloud) -> None:
    """Write ``cloud`` to any storage URI (atomically per file)."""
    storage.write_bytes(uri, ply_bytes(cloud))
