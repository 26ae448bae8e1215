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
    vol = np.asarray(volume)
    if vol.ndim != 3:
        raise ValueError(f"volume must be 3-D [z, y, x], got shape {vol.shape}")
    return image_data_bytes(vol.shape, origin_mm, spacing_mm, [(name, vol, 1)], scalars=name)


def image_data_bytes(
    shape_zyx: tuple[int, int, int],
    origin: tuple[float, float, float],
    spacing: tuple[float, float, float],
    arrays: list[tuple[str, np.ndarray, int]],
    *,
    vectors: str | None = None,
    scalars: str | None = None,
) -> bytes:
    """One VTK ImageData file (XML, base64 binary, UInt32 headers) on a regular grid of
    ``shape_zyx`` points, ``origin`` and ``spacing`` (x, y, z): ``arrays`` are (name, values,
    components) of point data, float32, values [iz, iy, ix] or [iz, iy, ix, component] (x
    fastest, VTK's order); ``vectors`` / ``scalars`` name the active ones. The one writer of
    the volumes' (:func:`vti_bytes`) and the vector fields' files (:mod:`lftrain.piv.field`,
    :mod:`lftrain.piv.formats`)."""
    nz, ny, nx = (int(n) for n in shape_zyx)
    ext = f"0 {nx - 1} 0 {ny - 1} 0 {nz - 1}"
    ox, oy, oz = (float(v) for v in origin)
    sx, sy, sz = (float(v) for v in spacing)
    body = ""
    for name, values, comps in arrays:
        raw = np.ascontiguousarray(values, dtype="<f4").tobytes()
        payload = base64.b64encode(struct.pack("<I", len(raw)) + raw).decode("ascii")
        body += (
            f'        <DataArray type="Float32" Name="{name}" NumberOfComponents="{comps}" '
            f'format="binary">{payload}</DataArray>\n'
        )
    active = (f' Vectors="{vectors}"' if vectors else "") + (f' Scalars="{scalars}"' if scalars else "")
    text = (
        '<?xml version="1.0"?>\n'
        '<VTKFile type="ImageData" version="1.0" byte_order="LittleEndian" header_type="UInt32">\n'
        f'  <ImageData WholeExtent="{ext}" Origin="{ox!r} {oy!r} {oz!r}" '
        f'Spacing="{sx!r} {sy!r} {sz!r}">\n'
        f'    <Piece Extent="{ext}">\n'
        f"      <PointData{active}>\n"
        f"{body}"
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
