"""PSF cross-check: the Mitsuba renderer against the analytic tracer across depth, and the render
speed against its error (``python -m lfsim psf --sweep``; docs/psf.md); and one particle's PSF
(``python -m lfsim psf --point``), written and read back as ``psf.h5`` here (:func:`write_psf`,
:func:`read_psf`).

Metrics of an image ``img`` against the exact ``ref`` (same window, flux units):

* ``ssim``: mean structural similarity (Wang et al. 2004: 11 x 11 Gaussian window, sigma 1.5,
  K1 = 0.01, K2 = 0.03, data range = the reference's peak) over the reference's lit bounding box
  plus a 4-pixel margin — as the paper's Fig. 13 compares PSFs;
* ``rel_l1`` = sum |img - ref| / sum ref;  ``flux_diff`` = (sum img - sum ref) / sum ref;
* ``peak_offset_px``: distance between the brightest pixels (flat-topped sub-images make this
  coarse); ``centroid_offset_px``: distance between the intensity centroids.
"""

from __future__ import annotations

import csv
import json
import math
import platform
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from lfsim.camera.config import Config, to_toml
from lfsim.camera.optics import Camera
from lfsim.common.hdf5 import check_confined
from lfsim.common.io import hdf5_bytes, output_file, write_bytes
from lfsim.common.plots import pyplot
from lfsim.common.settings import ConfigError
from lfsim.common.sysinfo import machine_name
from lfsim.fields.particles import generate_particles
from lfsim.renderers.analytic import Psf, RenderStats, render_image, render_psf
from lfsim.renderers.render import DEFAULT_RAYS, DEFAULT_SAMPLING, SAMPLINGS, render_mitsuba
from lfsim.renderers.scene import load_scene

#: default lateral positions (object space, mm): on a lens's conjugate centre, edge and corner
#: (x0 = 0.05 mm images onto the edge between two lenses at M = -1), and near the field's corner
POSITIONS: dict[str, tuple[float, float]] = {
    "lens centre": (0.0, 0.0),
    "lens edge": (0.05, 0.0),
    "lens corner": (0.05, 0.05),
    "field edge": (7.0, 7.0),
}
MARGIN_PX = 4


def _gauss_filter(img: np.ndarray, sigma: float = 1.5, radius: int = 5) -> np.ndarray:
    x = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(img, radius, mode="constant")
    out = np.apply_along_axis(lambda r: np.convolve(r, k, mode="valid"), 1, pad)
    return np.apply_along_axis(lambda c: np.convolve(c, k, mode="valid"), 0, out)


def ssim(img: np.ndarray, ref: np.ndarray, data_range: float | None = None) -> float:
    """Mean SSIM of two equally shaped images (Wang et al. 2004, Gaussian window)."""
    img = np.asarray(img, dtype=np.float64)
    ref = np.asarray(ref, dtype=np.float64)
    if img.shape != ref.shape:
        raise ValueError(f"shapes differ: {img.shape} vs {ref.shape}")
    L = float(data_range if data_range is not None else ref.max() - ref.min())
    if L <= 0:
        return 1.0 if np.array_equal(img, ref) else 0.0
    c1, c2 = (0.01 * L) ** 2, (0.03 * L) ** 2
    mu_x, mu_y = _gauss_filter(img), _gauss_filter(ref)
    sxx = _gauss_filter(img * img) - mu_x**2
    syy = _gauss_filter(ref * ref) - mu_y**2
    sxy = _gauss_filter(img * ref) - mu_x * mu_y
    s = ((2 * mu_x * mu_y + c1) * (2 * sxy + c2)) / ((mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2))
    return float(s.mean())


def _centroid(img: np.ndarray) -> np.ndarray:
    tot = img.sum()
    if tot <= 0:
        return np.array([np.nan, np.nan])
    r, c = np.indices(img.shape)
    return np.array([(r * img).sum() / tot, (c * img).sum() / tot])


def compare(img: np.ndarray, ref: np.ndarray) -> dict[str, float]:
    """The metrics of the module docstring (``img`` and ``ref`` on the same window)."""
    tot = float(ref.sum())
    peak_i = np.array(np.unravel_index(int(np.argmax(img)), img.shape))
    peak_r = np.array(np.unravel_index(int(np.argmax(ref)), ref.shape))
    return {
        "ssim": ssim(img, ref, data_range=float(ref.max())),
        "rel_l1": float(np.abs(img - ref).sum() / tot) if tot > 0 else float("nan"),
        "flux_diff": float((img.sum() - tot) / tot) if tot > 0 else float("nan"),
        "peak_offset_px": float(np.hypot(*(peak_i - peak_r))),
        "centroid_offset_px": float(np.hypot(*(_centroid(img) - _centroid(ref)))),
    }


def parse_range(text: str) -> list[float]:
    """``a:b:step`` (inclusive of b) or a comma list, in mm."""
    try:
        if ":" in text:
            a, b, step = (float(v) for v in text.split(":"))
            if step <= 0 or b < a:
                raise ValueError
            n = int(math.floor((b - a) / step + 1e-9)) + 1
            return [round(a + i * step, 10) for i in range(n)]
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise ValueError(
            f"expected A:B:STEP with STEP > 0 and B >= A, or a comma list (got {text!r})"
        ) from None


@dataclass
class SweepSettings:
    depths_mm: Sequence[float]
    positions: dict[str, tuple[float, float]]
    rays: Sequence[int]  # the PSF ladder
    samplers: Sequence[str]
    image_rays: Sequence[int]  # the paper-scale image ladder (C = image_concentration)
    image_concentration: float = 0.5
    diameter_mm: float = 0.010
    seed: int = 0

    def validate(self, source: str | None = None) -> None:
        """Raise :class:`ConfigError` naming the field of a value the sweep cannot use."""
        for name in ("rays", "image_rays"):
            values = list(getattr(self, name))
            if any(v < 1 for v in values):
                raise ConfigError(source, name, f"every value must be >= 1 (got {values})")
        for name in ("rays", "image_rays"):
            values = list(getattr(self, name))
            if any(v > MAX_RAYS for v in values):
                raise ConfigError(source, name, f"every value must be <= 2^30 (got {values})")
        depths = list(self.depths_mm)
        if not depths or not all(math.isfinite(z) for z in depths):
            raise ConfigError(source, "depths_mm", f"must be finite numbers (got {depths})")
        if not all(math.isfinite(v) for xy in self.positions.values() for v in xy):
            raise ConfigError(source, "positions", f"must be finite (got {self.positions})")
        if not (math.isfinite(self.image_concentration) and self.image_concentration > 0):
            raise ConfigError(
                source,
                "image_concentration",
                f"must be finite and > 0 (got {self.image_concentration})",
            )
        if not (math.isfinite(self.diameter_mm) and self.diameter_mm >= 0):
            raise ConfigError(
                source, "diameter_mm", f"must be finite and >= 0 (got {self.diameter_mm})"
            )
        if not 0 <= self.seed <= MAX_SEED:
            raise ConfigError(source, "seed", f"must lie in [0, 2^63 - 1] (got {self.seed})")
        bad = [v for v in self.samplers if v not in SAMPLINGS]
        if bad or not self.samplers:
            raise ConfigError(
                source,
                "samplers",
                f"choose from {', '.join(SAMPLINGS)} (got {','.join(self.samplers)!r})",
            )


#: the largest seed (stored as an int64 attribute; the renderers use 64 bits of it)
MAX_SEED = 2**63 - 1
#: the most rays per particle (the ray index is a 32-bit integer; lfsim.data.dataset.MAX_RAYS)
MAX_RAYS = 2**30


def check_point(
    cfg: Config,
    x: float,
    y: float,
    z: float,
    diameter_mm: float,
    *,
    flux: float = 1.0,
    rays: int = DEFAULT_RAYS,
    seed: int = 0,
    source: str | None = None,
) -> None:
    """Raise :class:`ConfigError` naming the field (``point``, ``diameter_um``, ``flux``,
    ``rays``, ``seed``) of a value :func:`render_point` cannot use: a coordinate that is not
    finite, a point on or behind the main lens (z <= -s_o), a diameter outside [0, lens pitch],
    a flux that is not finite and > 0, rays outside [1, 2^30], a seed outside [0, 2^63 - 1]."""
    src = source or "<psf point>"
    if not all(math.isfinite(v) for v in (x, y, z)):
        raise ConfigError(src, "point", f"must be three finite numbers (got {x}, {y}, {z})")
    so = Camera.from_config(cfg).object_distance
    if not z > -so:
        raise ConfigError(
            src,
            "point",
            f"z must be > -s_o = {-so:g} mm: the particle must lie in front of the main lens "
            f"(got {z:g})",
        )
    pitch_mm = cfg.mla.pitch_um / 1000.0
    if not (math.isfinite(diameter_mm) and 0 <= diameter_mm <= pitch_mm):
        raise ConfigError(
            src,
            "diameter_um",
            f"must lie in [0, {cfg.mla.pitch_um:g}] (got {diameter_mm * 1000:g})",
        )
    if not (math.isfinite(flux) and flux > 0):
        raise ConfigError(src, "flux", f"must be a finite number > 0 (got {flux})")
    if not (isinstance(rays, int) and 1 <= rays <= MAX_RAYS):
        raise ConfigError(src, "rays", f"must lie in [1, 2^30] (got {rays})")
    if not (isinstance(seed, int) and 0 <= seed <= MAX_SEED):
        raise ConfigError(src, "seed", f"must lie in [0, 2^63 - 1] (got {seed})")


def check_sweep(cfg: Config, st: SweepSettings, source: str | None = None) -> None:
    """:meth:`SweepSettings.validate`, then every (position, depth) of the sweep checked on
    ``cfg``'s camera like a point (:func:`check_point`: in front of the main lens, a diameter
    within the lens pitch); a :class:`ConfigError` names ``depths_mm``, ``positions`` or
    ``diameter_mm``."""
    st.validate(source)
    field = {"point": None, "diameter_um": "diameter_mm"}
    for x, y in st.positions.values():
        for z in st.depths_mm:
            try:
                check_point(cfg, x, y, z, st.diameter_mm, seed=st.seed, source=source)
            except ConfigError as exc:
                name = field.get(exc.field, exc.field) or "depths_mm"
                raise ConfigError(source, name, exc.message) from None


def render_point(
    cfg: Config,
    x: float,
    y: float,
    z: float,
    diameter_mm: float,
    *,
    flux: float = 1.0,
    renderer: str = "analytic",
    rays: int = DEFAULT_RAYS,
    sampling: str = DEFAULT_SAMPLING,
    seed: int = 0,
) -> tuple[Psf, int]:
    """One particle's PSF at (x, y, z) mm: the exact one (``renderer="analytic"``), or Mitsuba's
    with ``rays`` rays.

    The Mitsuba PSF is rendered on the whole sensor and cropped to its own lit pixels (not to
    the exact PSF's window: an ideal point on a lens edge or corner lights the neighbouring
    sub-images in one renderer and not in the other, as rounding decides). Its ``stats`` are
    then the rendered ones: ``flux_on_sensor`` the rendered sum, ``flux_off_mla`` the exact
    tracer's (geometry, no noise), ``flux_off_sensor`` the rest. :func:`exact_outside` says how
    much of it lies where the exact PSF is dark.

    Values are checked first (:func:`check_point`: :class:`ConfigError` naming the field).
    Returns (psf, rays per particle traced: 0 when exact or when no light reaches the sensor).
    """
    check_point(cfg, x, y, z, diameter_mm, flux=flux, rays=rays, seed=seed)
    cam = Camera.from_config(cfg)
    psf = render_psf(cam, x, y, z, diameter_mm, flux=flux)
    if renderer == "analytic" or not psf.image.size:
        return psf, 0
    res = render_mitsuba(
        load_scene(cfg),
        np.array([[x, y, z, diameter_mm, flux]]),
        rays,
        seed=seed,
        sampling=sampling,
    )
    lit_rows = np.flatnonzero(res.image.any(axis=1))
    lit_cols = np.flatnonzero(res.image.any(axis=0))
    if lit_rows.size:
        r0, r1, c0, c1 = lit_rows[0], lit_rows[-1] + 1, lit_cols[0], lit_cols[-1] + 1
        image = res.image[r0:r1, c0:c1]
    else:
        r0 = c0 = 0
        image = np.zeros((0, 0))
    on = float(image.sum())
    ex = psf.stats
    stats = RenderStats(
        particles=1,
        flux_total=float(flux),
        flux_on_sensor=on,
        flux_off_sensor=max(0.0, float(flux) - on - ex.flux_off_mla),
        flux_off_mla=ex.flux_off_mla,
        evaluations=0,
    )
    return Psf(image, int(r0), int(c0), stats), rays


def exact_outside(psf: Psf, exact: Psf, cam: Camera) -> float:
    """The flux of ``psf`` that lies outside ``exact``'s lit pixels grown by ``MARGIN_PX``
    (where the exact PSF is dark: light another renderer put into other sub-images)."""
    if not psf.image.size:
        return 0.0
    img = psf.full(cam)
    r0, c0, h, w = comparison_window(exact, cam) if exact.image.size else (0, 0, 0, 0)
    return float(img.sum() - img[r0 : r0 + h, c0 : c0 + w].sum())


# --------------------------------------------------------------------------------------------
# psf.h5: one PSF, written and read here


@dataclass(frozen=True)
class PsfFile:
    """A ``psf.h5`` read back: the float32 crop, its top-left sensor pixel, the other attributes
    (``x_mm``, ``y_mm``, ``depth_mm``, ``diameter_um``, ``flux``, ``flux_on_sensor``,
    ``flux_off_sensor``, ``flux_off_mla``, ``renderer``, ``rays_per_particle``, ``config_toml``)."""

    image: np.ndarray  # (h, w) float32; (0, 0) when no light reaches the sensor
    row0: int
    col0: int
    attrs: dict[str, Any]


def write_psf(
    path: str | Path,
    psf: Psf,
    cfg: Config,
    *,
    point: tuple[float, float, float],
    diameter_um: float,
    flux: float,
    renderer: str,
    rays_per_particle: int,
    what: str = "--out",
) -> None:
    """Write ``psf.h5`` atomically: dataset ``psf`` (float32 crop of the sensor) and attributes
    row0, col0 (the crop's top-left pixel), the particle, where the light went (``psf.stats``:
    the rendered PSF's, see :func:`render_point`) and the resolved config. Through
    :func:`lfsim.common.io.write_bytes` (a folder: BadInput; a full disk: EnvironmentFailure naming
    ``path``)."""
    x, y, z = point
    st = psf.stats

    def fill(f) -> None:
        f.create_dataset("psf", data=psf.image.astype(np.float32))
        f.attrs.update(
            {
                "row0": psf.row0,
                "col0": psf.col0,
                "x_mm": x,
                "y_mm": y,
                "depth_mm": z,
                "diameter_um": diameter_um,
                "flux": flux,
                "flux_on_sensor": st.flux_on_sensor,
                "flux_off_sensor": st.flux_off_sensor,
                "flux_off_mla": st.flux_off_mla,
                "renderer": renderer,
                "rays_per_particle": rays_per_particle,
                "config_toml": to_toml(cfg),
            }
        )

    # in memory, then written by Python: a full disk is an EnvironmentFailure naming the file
    write_bytes(path, hdf5_bytes(fill), what=what)


def read_psf(path: str | Path) -> PsfFile:
    """Read a file written by :func:`write_psf`."""
    with h5py.File(path, "r") as f:
        check_confined(f, path)  # BadInput: an external link, a virtual or external dataset
        image = f["psf"][...]
        attrs = {k: (v.item() if isinstance(v, np.generic) else v) for k, v in f.attrs.items()}
    return PsfFile(image, int(attrs.pop("row0")), int(attrs.pop("col0")), attrs)


def comparison_window(psf, cam: Camera) -> tuple[int, int, int, int]:
    """(row0, col0, height, width): a PSF's lit box grown by ``MARGIN_PX`` on every side, cut to
    the sensor: the window on which a rendered PSF is compared with the exact one."""
    h, w = psf.image.shape
    r0 = max(0, psf.row0 - MARGIN_PX)
    c0 = max(0, psf.col0 - MARGIN_PX)
    r1 = min(cam.pixels[1], psf.row0 + h + MARGIN_PX)
    c1 = min(cam.pixels[0], psf.col0 + w + MARGIN_PX)
    return r0, c0, r1 - r0, c1 - c0


def sweep_meta(cfg: Config, st: SweepSettings, rows: list[dict]) -> dict:
    """``meta.json`` of a sweep: the config, the machine, the Mitsuba variant, the settings and
    :func:`summarise` of the rows."""
    import mitsuba as mi  # heavy: Mitsuba

    return {
        "config": cfg.source,
        "config_toml": to_toml(cfg),
        "machine": machine_name(),
        "platform": platform.platform(),
        "variant": mi.variant(),
        "settings": {
            k: (list(v) if isinstance(v, tuple | list) else v) for k, v in vars(st).items()
        },
        "summary": summarise(rows),
    }


def sweep(cfg: Config, st: SweepSettings, progress=None) -> list[dict]:
    """PSF rows (``kind = "psf"``): every depth x position x (analytic, sampler x rays).
    The settings are checked first (:func:`check_sweep`)."""
    check_sweep(cfg, st)
    cam = Camera.from_config(cfg)
    scene = load_scene(cfg)
    rows: list[dict] = []
    for name, (x, y) in st.positions.items():
        for z in st.depths_mm:
            t0 = time.perf_counter()
            psf = render_psf(cam, x, y, z, st.diameter_mm)
            t_an = time.perf_counter() - t0
            base = {"kind": "psf", "position": name, "x_mm": x, "y_mm": y, "depth_mm": z}
            if psf.image.size == 0:
                rows.append(
                    {
                        **base,
                        "renderer": "analytic",
                        "rays": 0,
                        "sampler": "exact",
                        "ssim": float("nan"),
                        "rel_l1": float("nan"),
                        "seconds": t_an,
                        "note": "no light on the sensor",
                    }
                )
                continue
            r0, c0, h, w = comparison_window(psf, cam)
            ref = psf.full(cam)[r0 : r0 + h, c0 : c0 + w]
            rows.append(
                {
                    **base,
                    "renderer": "analytic",
                    "rays": 0,
                    "sampler": "exact",
                    **compare(ref, ref),
                    "seconds": t_an,
                }
            )
            table = np.array([[x, y, z, st.diameter_mm, 1.0]])
            for sampler in st.samplers:
                for n in st.rays:
                    res = render_mitsuba(
                        scene, table, n, seed=st.seed, sampling=sampler, crop=(r0, c0, h, w)
                    )
                    rows.append(
                        {
                            **base,
                            "renderer": "mitsuba",
                            "rays": int(n),
                            "sampler": sampler,
                            **compare(res.image, ref),
                            "seconds": res.seconds,
                        }
                    )
            if progress:
                progress(1)
    return rows


def image_pareto(cfg: Config, st: SweepSettings, log=print) -> list[dict]:
    """Image rows (``kind = "image"``): one field at C = ``image_concentration``, analytic and
    Mitsuba at each sampler x ``image_rays``, error against the analytic image, seconds."""
    cam = Camera.from_config(cfg)
    scene = load_scene(cfg)
    table = generate_particles(cfg, st.image_concentration, seed=st.seed)
    t0 = time.perf_counter()
    ref, _ = render_image(cam, table)
    t_an = time.perf_counter() - t0
    base = {
        "kind": "image",
        "position": f"C = {st.image_concentration} ppm",
        "x_mm": float("nan"),
        "y_mm": float("nan"),
        "depth_mm": float("nan"),
    }
    rows = [
        {
            **base,
            "renderer": "analytic",
            "rays": 0,
            "sampler": "exact",
            "ssim": 1.0,
            "rel_l1": 0.0,
            "flux_diff": 0.0,
            "seconds": t_an,
        }
    ]
    render_mitsuba(scene, table[:10], 256, seed=0)  # compile outside the timings
    for sampler in st.samplers:
        for n in st.image_rays:
            res = render_mitsuba(scene, table, n, seed=st.seed, sampling=sampler)
            tot = float(ref.sum())
            rows.append(
                {
                    **base,
                    "renderer": "mitsuba",
                    "rays": int(n),
                    "sampler": sampler,
                    "ssim": float("nan"),  # SSIM of a 3001^2 image: not computed (slow)
                    "rel_l1": float(np.abs(res.image - ref).sum() / tot),
                    "flux_diff": float((res.image.sum() - tot) / tot),
                    "seconds": res.seconds,
                }
            )
            log(
                f"  image C={st.image_concentration}: {sampler} 2^{int(round(math.log2(n)))} rays: "
                f"rel L1 {rows[-1]['rel_l1']:.4f} in {res.seconds:.2f} s"
            )
    return rows


# --------------------------------------------------------------------------------------------
# report and figures


COLUMNS = [
    "kind",
    "position",
    "x_mm",
    "y_mm",
    "depth_mm",
    "renderer",
    "rays",
    "sampler",
    "ssim",
    "rel_l1",
    "flux_diff",
    "peak_offset_px",
    "centroid_offset_px",
    "seconds",
]


def write_report(out: Path, rows: list[dict], meta: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    with output_file(out / "report.json") as tmp:
        tmp.write_text(json.dumps(rows, indent=1, allow_nan=True))
    with output_file(out / "meta.json") as tmp:
        tmp.write_text(json.dumps(meta, indent=1))
    with output_file(out / "report.csv") as tmp, open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in COLUMNS})


def summarise(rows: list[dict]) -> dict:
    """Worst SSIM over depth and position per (sampler, rays), and the image-level errors."""
    out: dict = {"psf_worst_ssim": {}, "psf_median_rel_l1": {}, "image": []}
    for r in rows:
        if r["kind"] != "psf" or r["renderer"] != "mitsuba":
            continue
        key = f"{r['sampler']} {r['rays']}"
        out["psf_worst_ssim"][key] = min(out["psf_worst_ssim"].get(key, 1.0), r["ssim"])
        out["psf_median_rel_l1"].setdefault(key, []).append(r["rel_l1"])
    out["psf_median_rel_l1"] = {k: float(np.median(v)) for k, v in out["psf_median_rel_l1"].items()}
    out["image"] = [
        {k: r[k] for k in ("renderer", "sampler", "rays", "rel_l1", "seconds")}
        for r in rows
        if r["kind"] == "image"
    ]
    return out


def figures(out: Path, rows: list[dict], cfg: Config, st: SweepSettings) -> list[Path]:
    """The sweep's figures in ``out``: SSIM against depth (when there are Mitsuba PSF rows),
    analytic and Mitsuba thumbnails per position, and the Pareto plot. Returns their paths."""
    plt = pyplot()
    made = []
    psf_rows = [r for r in rows if r["kind"] == "psf" and r["renderer"] == "mitsuba"]
    if psf_rows:
        made.append(_ssim_figure(out, psf_rows, st, plt))
    made += _thumbnail_figures(out, cfg, st, plt)
    made.append(_pareto_figure(out, rows, st, plt))
    return made


#: line style per sampler in the SSIM figure
_SAMPLER_STYLES = {"independent": ":", "stratified": "--", "lowdiscrepancy": "-"}


def _ssim_figure(out: Path, psf_rows: list[dict], st: SweepSettings, plt) -> Path:
    """1. SSIM against depth, one panel per position (paper Fig. 13): ``ssim_vs_depth.png``."""
    names = list(st.positions)
    fig, axes = plt.subplots(1, len(names), figsize=(4.2 * len(names), 3.6), dpi=80, squeeze=False)
    cmap = plt.get_cmap("viridis")
    styles = _SAMPLER_STYLES
    for ax, name in zip(axes[0], names, strict=True):
        for sampler in st.samplers:
            for i, n in enumerate(st.rays):
                sel = [
                    r
                    for r in psf_rows
                    if r["position"] == name and r["sampler"] == sampler and r["rays"] == n
                ]
                if not sel:
                    continue
                ax.semilogy(
                    [r["depth_mm"] for r in sel],
                    [max(1e-5, 1.0 - r["ssim"]) for r in sel],
                    styles.get(sampler, "-"),
                    color=cmap(i / max(1, len(st.rays) - 1)),
                    lw=1.0,
                    label=f"2^{int(round(math.log2(n)))}" if sampler == st.samplers[0] else None,
                )
        ax.axhline(0.01, color="k", lw=0.6)
        ax.set_title(name, fontsize=9)
        ax.set_xlabel("depth z (mm)")
        ax.grid(True, which="major", alpha=0.3)
    axes[0][0].set_ylabel("1 - SSIM vs analytic PSF")
    handles, labels = axes[0][-1].get_legend_handles_labels()
    for sampler in st.samplers:
        handles.append(plt.Line2D([], [], color="k", ls=styles.get(sampler, "-")))
        labels.append(sampler)
    axes[0][-1].legend(
        handles, labels, fontsize=6, loc="lower right", title="rays, sampler", title_fontsize=6
    )
    fig.suptitle(
        "Mitsuba PSF against the analytic PSF: 1 - SSIM, lower is better (black line: SSIM = 0.99)",
        fontsize=10,
    )
    fig.tight_layout()
    return _save(fig, out / "ssim_vs_depth.png", plt)


def _thumbnail_figures(out: Path, cfg: Config, st: SweepSettings, plt) -> list[Path]:
    """2. Thumbnails: analytic beside rendered (highest ray count, first sampler), by depth
    (the paper's depths within the sweep's, else its first nine), one figure per position:
    ``psf_thumbnails_POSITION.png``."""
    cam = Camera.from_config(cfg)
    scene = load_scene(cfg)
    depths = [
        z
        for z in (-10.0, -5.0, -3.55, -1.7, 0.0, 1.7, 3.55, 5.0, 10.0)
        if min(st.depths_mm) - 1e-9 <= z <= max(st.depths_mm) + 1e-9
    ] or list(st.depths_mm)[:9]
    made = []
    for name, (x, y) in st.positions.items():
        fig, axes = plt.subplots(
            2, len(depths), figsize=(1.6 * len(depths), 3.6), dpi=110, squeeze=False
        )
        for j, z in enumerate(depths):
            psf = render_psf(cam, x, y, z, st.diameter_mm)
            if psf.image.size == 0:
                continue
            r0, c0, h, w = comparison_window(psf, cam)
            ref = psf.full(cam)[r0 : r0 + h, c0 : c0 + w]
            res = render_mitsuba(
                scene,
                np.array([[x, y, z, st.diameter_mm, 1.0]]),
                max(st.rays),
                seed=st.seed,
                sampling=st.samplers[0],
                crop=(r0, c0, h, w),
            )
            vmax = float(ref.max())
            for i, img in enumerate((ref, res.image)):
                axes[i][j].imshow(img, cmap="magma", vmin=0, vmax=vmax, interpolation="nearest")
                axes[i][j].set_xticks([])
                axes[i][j].set_yticks([])
            axes[0][j].set_title(f"z = {z:g}", fontsize=8)
        axes[0][0].set_ylabel("analytic", fontsize=8)
        axes[1][0].set_ylabel(f"Mitsuba 2^{int(round(math.log2(max(st.rays))))}", fontsize=8)
        fig.suptitle(f"PSF at the {name} ({x:g}, {y:g}) mm", fontsize=9)
        fig.tight_layout()
        made.append(_save(fig, out / f"psf_thumbnails_{name.replace(' ', '_')}.png", plt))
    return made


def _pareto_figure(out: Path, rows: list[dict], st: SweepSettings, plt) -> Path:
    """3. Pareto: error against seconds, per PSF and per paper-scale image: ``pareto.png``."""
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for ax, kind, title in (
        (axes[0], "psf", "per PSF (median over depths and positions)"),
        (axes[1], "image", f"per image, C = {st.image_concentration} ppm"),
    ):
        sel = [r for r in rows if r["kind"] == kind]
        if not sel:
            ax.set_visible(False)
            continue
        _pareto_panel(ax, sel, st.samplers, title)
    fig.tight_layout()
    return _save(fig, out / "pareto.png", plt)


def _pareto_panel(ax, sel: list[dict], samplers: Sequence[str], title: str) -> None:
    """One Pareto panel: per sampler the median (seconds, relative L1) of each ray count,
    and the analytic renderer's median seconds as a star on the axis (its error is 0)."""
    for sampler in samplers:
        pts = {}
        for r in sel:
            if r["renderer"] == "mitsuba" and r["sampler"] == sampler:
                pts.setdefault(r["rays"], []).append((r["seconds"], r["rel_l1"]))
        if not pts:
            continue
        ns = sorted(pts)
        t = [np.median([p[0] for p in pts[n]]) for n in ns]
        e = [np.median([p[1] for p in pts[n]]) for n in ns]
        ax.loglog(t, e, "o-", label=sampler)
        for n, ti, ei in zip(ns, t, e, strict=True):
            ax.annotate(
                f"2^{int(round(math.log2(n)))}",
                (ti, ei),
                fontsize=6,
                xytext=(3, 3),
                textcoords="offset points",
            )
    an = [r["seconds"] for r in sel if r["renderer"] == "analytic"]
    if an:
        floor = ax.get_ylim()[0]
        ax.scatter(
            [np.median(an)],
            [floor],
            marker="*",
            s=160,
            color="k",
            zorder=5,
            label="analytic (exact: error 0)",
            clip_on=False,
        )
    ax.set_xlabel("seconds")
    ax.set_ylabel("relative L1 error vs analytic")
    ax.set_title(title, fontsize=9)
    ax.legend(fontsize=7)
    ax.grid(True, which="both", alpha=0.3)


def _save(fig, path: Path, plt) -> Path:
    try:
        with output_file(path) as tmp:
            fig.savefig(tmp, format="png")
    finally:
        plt.close(fig)
    return path
