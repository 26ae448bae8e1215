"""``lftrain evaluate --flows``: the pictures of :func:`lftrain.piv.flows_protocol.run_flows_protocol`'s
result: ``mean-NN.png`` (slices of every group's mean field, per method beside the truth),
``profile-NN.png`` (cylinder groups: the streamwise component across the wake, Fig. 16) and
``errors_c.png`` / ``errors_noise.png`` (the errors against C and against the noise level)."""

from __future__ import annotations

import io

import numpy as np

from lfsim.common.io import write_bytes
from lfsim.common.plots import pyplot
from lftrain.methods.registry import LABELS
from lftrain.piv.flows_protocol import FlowResult, true_displacement_vox

__all__ = ["save_figures"]


def save_figures(stage, report: dict, res: FlowResult) -> list[str]:
    """Write the pictures into the folder ``stage``; returns their names (report.json's
    ``figures``)."""
    ins, truths, centres_mm, summary = res.ins, res.truths, res.centres_mm, res.summary

    def put(name: str, data: bytes) -> None:
        write_bytes(stage / name, data, what="--out")

    figures = []
    for e in res.means:
        pi = ins[e["input"]]
        flow, tv, keep, axis, vref = truths[e["input"]]
        name = f"mean-{e['group']:02d}.png"
        put(name, _mean_png(e, tv, keep, axis, centres_mm, pi, flow))
        figures.append(name)
        if flow.name == "cylinder":
            name = f"profile-{e['group']:02d}.png"
            put(name, _profile_png(e, tv, keep, axis, centres_mm, pi, flow, report["voxel_mm"]))
            figures.append(name)
    by_c = [r for r in summary if r["kind"] == "C"]
    if len({(r["input"], r["concentration_ppm"]) for r in by_c}) > len(ins):
        put("errors_c.png", _curve_png(by_c, "concentration_ppm", "C (ppm)"))
        figures.append("errors_c.png")
    by_mu = [r for r in summary if r["kind"] == "mu"]
    if by_mu:
        put("errors_noise.png", _curve_png(by_mu, "mu", "noise level µ"))
        figures.append("errors_noise.png")
    return figures


def _mean_png(e, tv, keep, axis, centres_mm, pi, flow) -> bytes:
    """x-y slices (up to 5 depths) of the mean field per method beside the truth: the colour the
    streamwise component (voxels per frame), arrows the in-plane (u, v) (Fig. 14)."""
    plt = pyplot()
    fields = {"analytic truth": tv, **{LABELS[m]: v for m, v in e["methods"].items()}}
    x, y, z = centres_mm
    gz = len(z)
    ks = sorted({int(round(v)) for v in np.linspace(0, gz - 1, min(5, gz))})
    # one colour scale for all rows: the 2nd to 98th percentile of every field, at least 0.2
    # voxel wide (a uniform truth is one value)
    vals = np.concatenate([np.asarray(v[axis])[keep].ravel() for v in fields.values()])
    vals = vals[np.isfinite(vals)]
    lo, hi = (float(q) for q in np.percentile(vals, [2, 98])) if vals.size else (0.0, 1.0)
    if hi - lo < 0.2:
        mid = 0.5 * (lo + hi)
        lo, hi = mid - 0.1, mid + 0.1
    fig, axes = plt.subplots(len(fields), len(ks), figsize=(2.3 * len(ks) + 1.4, 2.3 * len(fields)),
                             squeeze=False)  # fmt: skip
    X, Y = np.meshgrid(x, y)

    def half(c: np.ndarray) -> float:  # half the vector spacing (one vector: a quarter mm)
        return 0.5 * float(c[1] - c[0]) if len(c) > 1 else 0.25

    ext = [x[0] - half(x), x[-1] + half(x), y[0] - half(y), y[-1] + half(y)]
    im = None
    for row, (name, v) in enumerate(fields.items()):
        for col, k in enumerate(ks):
            ax = axes[row][col]
            sc = np.where(keep[k], v[axis, k], np.nan)
            im = ax.imshow(sc, origin="lower", extent=ext, vmin=lo,
                           vmax=hi, cmap="viridis", interpolation="bilinear", aspect="equal")  # fmt: skip
            ax.quiver(X, Y, np.where(keep[k], v[0, k], np.nan), np.where(keep[k], v[1, k], np.nan),
                      color="white", pivot="mid", width=0.008)  # fmt: skip
            if row == 0:
                ax.set_title(f"z = {z[k]:.2f} mm", fontsize=8)
            if col == 0:
                ax.set_ylabel(f"{name}\ny (mm)", fontsize=8)
            ax.tick_params(labelsize=6)
    fig.colorbar(im, ax=[a for r in axes for a in r], shrink=0.6,
                 label=f"{'uvw'[axis]} (voxels per frame)")  # fmt: skip
    fig.suptitle(f"mean over {len(e['methods']) and _pairs_in(e, pi)} pairs: {pi.flow_text}, "
                 f"dt {pi.dt_s:g} s, C {e['concentration_ppm']:g} ppm ({pi.renderer})",
                 fontsize=8)  # fmt: skip
    return _png(fig, plt)


def _pairs_in(e, pi) -> int:
    return sum(1 for _, _, c in pi.pairs if c == e["concentration_ppm"])


def _profile_png(e, tv, keep, axis, centres_mm, pi, flow, voxel: float) -> bytes:
    """The streamwise component of the mean field across the stream, at the vector row nearest
    3 diameters downstream of the cylinder's axis and the depth nearest its centre (Fig. 16)."""
    plt = pyplot()
    x, y, z = centres_mm
    ia = "xyz".index(flow.axis)
    js = "xyz".index(flow.stream)
    jn = 3 - ia - js
    c0 = np.array([flow.x0_mm, flow.y0_mm, flow.z0_mm])
    target = c0[js] + 3.0 * flow.d_mm
    coords = centres_mm
    idx = [0, 0, 0]  # (x, y, z) index of the line's fixed coordinates
    idx[js] = int(np.argmin(np.abs(coords[js] - target)))
    idx[ia] = int(np.argmin(np.abs(coords[ia] - c0[ia])))
    sl: list = [None, None, None]  # array order z, y, x
    for a in range(3):
        sl[2 - a] = slice(None) if a == jn else idx[a]
    fig, ax = plt.subplots(figsize=(5, 3.4))
    # the analytic truth along the whole line (the centred displacement), and at the vectors
    line = np.linspace(coords[jn][0], coords[jn][-1], 101)
    pts = np.zeros((len(line), 3))
    for a in range(3):
        pts[:, a] = line if a == jn else coords[a][idx[a]]
    dense = true_displacement_vox(flow, pts, pi.dt_s, voxel)[:, axis]
    ax.plot(line, np.where(flow.solid(pts), np.nan, dense), "k-", lw=1, label="analytic")
    ax.plot(coords[jn], tv[axis][tuple(sl)], "ks", ms=4, label="analytic at the vectors")
    for m, v in e["methods"].items():
        ax.plot(coords[jn], v[axis][tuple(sl)], "o-", ms=3, label=LABELS[m])
    ax.set_xlabel(f"{'xyz'[jn]} (mm)")
    ax.set_ylabel(f"{'uvw'[axis]} (voxels per frame)")
    ax.set_title(f"{'xyz'[js]} = {coords[js][idx[js]]:.2f} mm ({(coords[js][idx[js]] - c0[js]) / flow.d_mm:.1f} d), "
                 f"{'xyz'[ia]} = {coords[ia][idx[ia]]:.2f} mm; U = {flow.u_mm_s:g} mm/s", fontsize=8)  # fmt: skip
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _png(fig, plt)


def _curve_png(rows, key: str, label: str) -> bytes:
    """RMS of u, v, w (and the share of valid vectors) against ``key`` per method."""
    plt = pyplot()
    fig, axes = plt.subplots(1, 4, figsize=(13, 3.2))
    for m in dict.fromkeys(r["method"] for r in rows):
        for inp in sorted({r["input"] for r in rows}):
            rs = sorted((r for r in rows if r["method"] == m and r["input"] == inp),
                        key=lambda r: r[key])  # fmt: skip
            if not rs:
                continue
            xs = [r[key] for r in rs]
            lab = LABELS[m] + (f" (input {inp})" if len({r["input"] for r in rows}) > 1 else "")
            for k, comp in enumerate("uvw"):
                axes[k].plot(xs, [r[f"rms_{comp}_vox"] for r in rs], "o-", ms=3, label=lab)
            axes[3].plot(xs, [r["valid_pct"] for r in rs], "o-", ms=3, label=lab)
    for k, comp in enumerate("uvw"):
        axes[k].set_ylabel(f"RMS error of {comp} (voxels)")
    axes[3].set_ylabel("valid vectors (%)")
    for ax in axes:
        ax.set_xlabel(label)
        if key == "mu":
            ax.set_xscale("symlog", linthresh=0.002)
    axes[0].legend(fontsize=6)
    fig.tight_layout()
    return _png(fig, plt)


def _png(fig, plt) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    plt.close(fig)
    return buf.getvalue()
