"""A VTK ImageData file (.vti, XML, base64 binary) that ParaView opens, for reconstructed volumes."""

from __future__ import annotations

import base64
import re
import struct
from pathlib import Path

import numpy as np

from lfsim.common.io import write_bytes


def write_vti(
    path: str | Path,
    volume: np.ndarray,
    origin_mm: tuple[float, float, float],
    spacing_mm: tuple[float, float, float],
    name: str = "intensity",
) -> None:
    """Write ``volume`` [iz, iy, ix] (x varies fastest, VTK's order) as float32 point data
    (:func:`vti_bytes`), atomically (:func:`lfsim.common.io.write_bytes`).

    ``origin_mm`` is the centre of voxel (0, 0, 0) as (x, y, z); ``spacing_mm`` the voxel size.
    """
    write_bytes(path, vti_bytes(volume, origin_mm, spacing_mm, name), what="--vti")


def vti_bytes(
    volume: np.ndarray,
    origin_mm: tuple[float, float, float],
    spacing_mm: tuple[float, float, float],
    name: str = "intensity",
) -> bytes:
    """The .vti file :func:`write_vti` writes, as bytes."""

    vol = np.ascontiguousarray(volume, dtype="<f4")
    if vol.ndim != 3:
        raise ValueError(f"volume must be 3-D [z, y, x], got shape {vol.shape}")
    nz, ny, nx = vol.shape
    raw = vol.tobytes()
    payload = base64.b64encode(struct.pack("<I", len(raw)) + raw).decode("ascii")
    ox, oy, oz = (float(v) for v in origin_mm)
    sx, sy, sz = (float(v) for v in spacing_mm)
    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt32">\n'
        f'  <ImageData WholeExtent="0 {nx - 1} 0 {ny - 1} 0 {nz - 1}" '
        f'Origin="{ox!r} {oy!r} {oz!r}" Spacing="{sx!r} {sy!r} {sz!r}">\n'
        f'    <Piece Extent="0 {nx - 1} 0 {ny - 1} 0 {nz - 1}">\n'
        f'      <PointData Scalars="{name}">\n'
        f'        <DataArray type="Float32" Name="{name}" format="binary">{payload}</DataArray>\n'
        "      </PointData>\n"
        "    </Piece>\n"
        "  </ImageData>\n"
        "</VTKFile>\n"
    )
    return text.encode("ascii")


def read_vti(path: str | Path) -> tuple[np.ndarray, tuple[float, ...], tuple[float, ...]]:
    """Read back what :func:`write_vti` writes: (volume [z, y, x], origin, spacing)."""
    text = Path(path).read_text()
    ext = [int(v) for v in re.search(r'WholeExtent="([^"]+)"', text).group(1).split()]
    origin = tuple(float(v) for v in re.search(r'Origin="([^"]+)"', text).group(1).split())
    spacing = tuple(float(v) for v in re.search(r'Spacing="([^"]+)"', text).group(1).split())
    blob = base64.b64decode(re.search(r'format="binary">([^<]+)<', text).group(1))
    (n,) = struct.unpack("<I", blob[:4])
    data = np.frombuffer(blob[4 : 4 + n], dtype="<f4")
    nx, ny, nz = ext[1] + 1, ext[3] + 1, ext[5] + 1
    return data.reshape(nz, ny, nx), origin, spacing
