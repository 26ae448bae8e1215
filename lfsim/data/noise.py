"""Sensor noise on raw light-field images normalised to [0, 1] (pure numpy).

Two models:

* **Gaussian (the paper's augmentation).** Interpretation of the paper's "Gaussian noise with
  mean level µ": to every pixel add an independent draw from N(mu, mu^2) — mean level mu,
  standard deviation mu — then clip to [0, 1]. mu is in units of the normalised image (a
  fraction of full scale); the paper uses mu from 0.002 to 0.02 and also tests mu = 0.2.
  :func:`gaussian_noise`; :func:`sample_mu` draws mu for augmentation.
* **Physical camera (beyond the paper).** Photon shot noise (Poisson in the expected
  photo-electrons), Gaussian read noise in electrons, full-well saturation, an ADC gain that maps
  the full well to 2^bits - 1, quantisation to integer digital numbers (DN) and clipping; the
  result is DN / (2^bits - 1). :func:`camera_noise`.

:class:`NoiseSpec` names one of these (or none) with its parameters, parses it from a CLI string,
records it as flat ``noise_*`` attributes in a shard (``docs/shards.md``) and applies it.

Every random draw comes from the caller's :class:`numpy.random.Generator`, so the same generator
state gives the same noise. Draws are made in float64 whatever the image dtype, so the noise
realisation does not depend on the dtype.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np

from lfsim.common.finite import nonfinite

__all__ = [
    "gaussian_noise",
    "sample_mu",
    "camera_noise",
    "NoiseSpec",
    "NOISE_KINDS",
    "DEFAULT_FULL_WELL_E",
    "DEFAULT_READ_NOISE_E",
    "DEFAULT_BITS",
    "PAPER_MU_RANGE",
    "PAPER_MU_LEVELS",
    "seed_sequence",
    "rng_for",
]

NOISE_KINDS = ("none", "gaussian", "camera")

#: the paper's range of the augmentation noise level mu (section 3.3: 0.002 to 0.02)
PAPER_MU_RANGE = (0.002, 0.02)
#: the noise levels of the paper's noise study (Fig. 11 d-f: 0.002 ... 0.02, and 0.2)
PAPER_MU_LEVELS = (0.002, 0.005, 0.01, 0.02, 0.2)

#: full-well capacity of a typical scientific CMOS pixel of ~5.5 µm (electrons)
DEFAULT_FULL_WELL_E = 20000.0
#: read noise of a typical scientific CMOS camera (electrons rms)
DEFAULT_READ_NOISE_E = 5.0
#: ADC resolution (the paper's camera class: 12-bit)
DEFAULT_BITS = 12


def _check_rng(rng: Any) -> None:
    if not isinstance(rng, np.random.Generator):
        raise TypeError(
            f"rng must be a numpy.random.Generator (np.random.default_rng(seed)), got {type(rng).__name__}"
        )


def _check_float_image(image: Any, name: str) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise TypeError(f"{name} must be a numpy array, got {type(image).__name__}")
    if image.dtype not in (np.float32, np.float64):
        raise TypeError(f"{name} must be float32 or float64, got {image.dtype}")
    return image


def _check_real(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise ValueError(f"{name} must be a number (got {value!r})")
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite (got {value!r})")
    return value


def _check_mu(mu: Any) -> float:
    mu = _check_real(mu, "mu")
    if not 0.0 <= mu <= 1.0:
        raise ValueError(f"mu must be in [0, 1] (got {mu!r})")
    return mu


def gaussian_noise(
    image: np.ndarray, mu: float, rng: np.random.Generator, *, clip: bool = True
) -> np.ndarray:
    """The paper's Gaussian noise: add N(mu, mu^2) to every pixel independently, then clip.

    Args:
        image: float32 or float64 array of any shape (an image (rows, cols) or a batch
            (B, rows, cols)), normalised to [0, 1].
        mu: the noise level in [0, 1], in units of the normalised image: the mean *and* the
            standard deviation of the added noise.
        rng: the generator the draws come from (one standard normal per element, float64).
        clip: clip the result to [0, 1] (default). Without it the sum is returned as is.

    Returns:
        A new array of the same shape and dtype. ``mu = 0`` returns an unmodified copy (no
        draws, no clipping).
    """
    image = _check_float_image(image, "image")
    mu = _check_mu(mu)
    _check_rng(rng)
    if mu == 0.0:
        return image.copy()
    noisy = image.astype(np.float64) + (mu + mu * rng.standard_normal(image.shape))
    if clip:
        np.clip(noisy, 0.0, 1.0, out=noisy)
    return noisy.astype(image.dtype, copy=False)


def sample_mu(
    rng: np.random.Generator, low: float = PAPER_MU_RANGE[0], high: float = PAPER_MU_RANGE[1]
) -> float:
    """Draw a Gaussian noise level for augmentation, log-uniform in [low, high].

    Log-uniform rather than uniform because the paper's levels span a decade (0.002 to 0.02):
    a uniform draw would put 90 % of the samples above 0.004 and almost none near the low end,
    whereas log-uniform gives every factor of the range the same share (as many draws in
    [0.002, 0.0063] as in [0.0063, 0.02]).

    Args:
        rng: the generator (one uniform draw).
        low, high: the range, 0 < low <= high <= 1; ``low == high`` returns ``low``.
    """
    _check_rng(rng)
    low = _check_real(low, "low")
    high = _check_real(high, "high")
    if not 0.0 < low <= 1.0:
        raise ValueError(f"low must be in (0, 1] (got {low!r})")
    if not low <= high <= 1.0:
        raise ValueError(f"high must be in [low, 1] = [{low!r}, 1] (got {high!r})")
    if low == high:
        return low
    return float(math.exp(rng.uniform(math.log(low), math.log(high))))


def _camera_params(
    full_well_e: Any, photons_per_unit: Any, read_noise_e: Any, bits: Any
) -> tuple[float, float, float, int]:
    full_well_e = _check_real(full_well_e, "full_well_e")
    if not full_well_e > 0:
        raise ValueError(f"full_well_e must be > 0 (got {full_well_e!r})")
    if photons_per_unit is None:
        photons_per_unit = full_well_e
    photons_per_unit = _check_real(photons_per_unit, "photons_per_unit")
    if not photons_per_unit > 0:
        raise ValueError(f"photons_per_unit must be > 0 (got {photons_per_unit!r})")
    read_noise_e = _check_real(read_noise_e, "read_noise_e")
    if not read_noise_e >= 0:
        raise ValueError(f"read_noise_e must be >= 0 (got {read_noise_e!r})")
    if isinstance(bits, bool) or not isinstance(bits, numbers.Integral):
        raise ValueError(f"bits must be an integer (got {bits!r})")
    bits = int(bits)
    if not 1 <= bits <= 24:
        raise ValueError(f"bits must be in 1..24 (got {bits!r})")
    return full_well_e, photons_per_unit, read_noise_e, bits


def camera_noise(
    flux_image: np.ndarray,
    rng: np.random.Generator,
    *,
    full_well_e: float = DEFAULT_FULL_WELL_E,
    photons_per_unit: float | None = None,
    read_noise_e: float = DEFAULT_READ_NOISE_E,
    bits: int = DEFAULT_BITS,
) -> np.ndarray:
    """A physical camera: shot noise, read noise, saturation, gain and quantisation.

    Per pixel, with ``lam = flux * photons_per_unit`` the expected photo-electrons:

    1. ``e = Poisson(lam) + N(0, read_noise_e^2)``  (electrons);
    2. ``DN = clip(rint(e * (2^bits - 1) / full_well_e), 0, 2^bits - 1)``  (digital numbers):
       the gain maps the full well to the top code, so a pixel at or above the full well
       saturates at 2^bits - 1 (read noise cannot pull it below);
    3. return ``DN / (2^bits - 1)``.

    In the linear range (away from 0 and the full well) the output has mean
    ``lam / full_well_e`` and variance ``(lam + read_noise_e^2) / full_well_e^2`` plus the
    quantisation variance ``1 / (12 (2^bits - 1)^2)``. Dark pixels are clipped at 0, as after
    black-level subtraction, so their mean is biased upwards by about ``0.4 read_noise_e``.

    Args:
        flux_image: float32 or float64 array of any shape, the noise-free image in flux units,
            >= 0 and finite (for a raw image normalised to [0, 1], 1 is the brightest pixel).
        rng: the generator (one Poisson draw per pixel with flux > 0, in C order, then one
            standard normal per pixel when ``read_noise_e > 0``).
        full_well_e: full-well capacity in electrons (default 20000 e-, a ~5.5 µm sCMOS pixel).
        photons_per_unit: photo-electrons per unit of ``flux_image`` (the exposure, quantum
            efficiency folded in); default ``full_well_e``, so a value of 1 just fills the well.
        read_noise_e: read noise in electrons rms (default 5 e-).
        bits: ADC resolution; the full well maps to 2^bits - 1 (default 12).

    Returns:
        float32 array of the same shape in [0, 1], every value a multiple of 1 / (2^bits - 1).
    """
    flux_image = _check_float_image(flux_image, "flux_image")
    _check_rng(rng)
    full_well_e, photons_per_unit, read_noise_e, bits = _camera_params(
        full_well_e, photons_per_unit, read_noise_e, bits
    )
    flux = flux_image.astype(np.float64)
    why = nonfinite(flux, "pixels")
    if why:
        raise ValueError(f"flux_image: {why}")
    if flux.size and flux.min() < 0:
        raise ValueError(f"flux_image must be >= 0 (min {flux.min()!r})")
    lam = flux * photons_per_unit
    if lam.size and lam.max() > 1e15:
        raise ValueError(
            f"flux_image * photons_per_unit must be <= 1e15 electrons (got {lam.max():.3g})"
        )
    # Poisson(0) is 0: draw only where light falls (raw LF images are mostly dark, and the
    # Poisson draw is the slow step); the draws stay a function of the image and the rng
    electrons = np.zeros(lam.shape)
    lit = lam > 0
    electrons[lit] = rng.poisson(lam[lit])
    if read_noise_e > 0:
        electrons += read_noise_e * rng.standard_normal(lam.shape)
    top = float(2**bits - 1)
    dn = np.rint(electrons * (top / full_well_e))
    np.clip(dn, 0.0, top, out=dn)
    return (dn / top).astype(np.float32)


@dataclass(frozen=True)
class NoiseSpec:
    """Which noise to apply, with its parameters; recorded in shards as ``noise_*`` attributes.

    Only the parameters of ``kind`` may differ from their defaults (a ``mu`` on a camera spec
    is an error, not silently ignored). For a camera spec ``photons_per_unit=None`` resolves to
    ``full_well_e`` at construction, so the recorded attributes are explicit.

    CLI strings (:meth:`parse`): ``none``, ``gaussian:0.01`` (or ``gaussian:mu=0.01``),
    ``camera``, ``camera:read_noise_e=3,bits=12``.
    """

    kind: Literal["none", "gaussian", "camera"] = "none"
    #: gaussian: mean and standard deviation of the added noise (normalised image units)
    mu: float = 0.0
    #: camera: full-well capacity (electrons)
    full_well_e: float = DEFAULT_FULL_WELL_E
    #: camera: photo-electrons per unit of image value (None: full_well_e)
    photons_per_unit: float | None = None
    #: camera: read noise (electrons rms)
    read_noise_e: float = DEFAULT_READ_NOISE_E
    #: camera: ADC bits
    bits: int = DEFAULT_BITS

    _PARAMS: ClassVar[dict[str, tuple[str, ...]]] = {
        "none": (),
        "gaussian": ("mu",),
        "camera": ("full_well_e", "photons_per_unit", "read_noise_e", "bits"),
    }

    def __post_init__(self) -> None:
        if self.kind not in NOISE_KINDS:
            raise ValueError(
                f"noise kind must be one of {', '.join(NOISE_KINDS)} (got {self.kind!r})"
            )
        # parameters of other kinds must keep their defaults
        for f in dataclasses.fields(self):
            if f.name != "kind" and f.name not in self._PARAMS[self.kind]:
                if getattr(self, f.name) != f.default:
                    raise ValueError(f"{f.name} does not apply to noise kind {self.kind!r}")
        mu = _check_mu(self.mu)
        if self.kind == "gaussian" and mu == 0.0:
            raise ValueError("mu must be > 0 for gaussian noise (use kind 'none' for no noise)")
        object.__setattr__(self, "mu", mu)
        if self.kind == "camera":
            fw, ppu, rn, bits = _camera_params(
                self.full_well_e, self.photons_per_unit, self.read_noise_e, self.bits
            )
            object.__setattr__(self, "full_well_e", fw)
            object.__setattr__(self, "photons_per_unit", ppu)
            object.__setattr__(self, "read_noise_e", rn)
            object.__setattr__(self, "bits", bits)

    # ----------------------------------------------------------------------------------------

    def apply(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Apply the noise: ``none`` returns a copy; ``gaussian`` keeps the dtype; ``camera``
        returns float32 (see :func:`gaussian_noise`, :func:`camera_noise`)."""
        if self.kind == "gaussian":
            return gaussian_noise(image, self.mu, rng)
        if self.kind == "camera":
            return camera_noise(
                image,
                rng,
                full_well_e=self.full_well_e,
                photons_per_unit=self.photons_per_unit,
                read_noise_e=self.read_noise_e,
                bits=self.bits,
            )
        _check_float_image(image, "image")
        return image.copy()

    def to_attrs(self) -> dict[str, str | int | float]:
        """Flat ``noise_*`` attributes: ``noise_kind`` and the parameters of that kind only."""
        attrs: dict[str, str | int | float] = {"noise_kind": self.kind}
        for name in self._PARAMS[self.kind]:
            attrs[f"noise_{name}"] = getattr(self, name)
        return attrs

    @classmethod
    def from_attrs(cls, attrs: dict[str, Any]) -> NoiseSpec:
        """Inverse of :meth:`to_attrs`. Keys without the ``noise_`` prefix are ignored (pass a
        sample's whole attrs); no ``noise_*`` key at all means ``none``."""
        noise = {k[len("noise_") :]: v for k, v in attrs.items() if k.startswith("noise_")}
        if not noise:
            return cls()
        if "kind" not in noise:
            raise ValueError(f"noise attributes without noise_kind: {sorted(noise)}")
        kind = noise.pop("kind")
        kind = kind.decode() if isinstance(kind, bytes) else str(kind)
        if kind not in NOISE_KINDS:
            raise ValueError(f"noise_kind must be one of {', '.join(NOISE_KINDS)} (got {kind!r})")
        allowed = cls._PARAMS[kind]
        unknown = sorted(set(noise) - set(allowed))
        if unknown:
            raise ValueError(f"attribute noise_{unknown[0]} does not apply to noise kind {kind!r}")
        kwargs: dict[str, Any] = {}
        for name, value in noise.items():
            value = value.item() if isinstance(value, np.generic) else value
            kwargs[name] = value
        return cls(kind=kind, **kwargs)  # type: ignore[arg-type]

    @classmethod
    def parse(cls, text: str) -> NoiseSpec:
        """Parse a CLI string: ``none``, ``gaussian:MU``, ``gaussian:mu=MU``, ``camera`` or
        ``camera:KEY=VALUE,...`` with keys full_well_e, photons_per_unit, read_noise_e, bits.

        Raises ValueError naming the bad part.
        """
        if not isinstance(text, str):
            raise ValueError(f"noise spec must be a string (got {text!r})")
        kind, sep, rest = text.strip().partition(":")
        kind = kind.strip()
        if kind not in NOISE_KINDS:
            raise ValueError(
                f"noise spec {text!r}: unknown kind {kind!r} (known: {', '.join(NOISE_KINDS)})"
            )
        allowed = cls._PARAMS[kind]
        rest = rest.strip()
        if sep and not rest:
            raise ValueError(f"noise spec {text!r}: nothing after ':'")
        kwargs: dict[str, Any] = {}
        for index, item in enumerate(rest.split(",") if rest else []):
            item = item.strip()
            key, eq, value = item.partition("=")
            key, value = key.strip(), value.strip()
            if not eq:
                if kind == "gaussian" and index == 0:
                    key, value = "mu", key  # gaussian:0.01
                else:
                    raise ValueError(f"noise spec {text!r}: {item!r} is not KEY=VALUE")
            if key not in allowed:
                known = f"known: {', '.join(allowed)}" if allowed else f"{kind} takes no parameters"
                raise ValueError(f"noise spec {text!r}: unknown parameter {key!r} ({known})")
            if key in kwargs:
                raise ValueError(f"noise spec {text!r}: {key} given twice")
            try:
                kwargs[key] = int(value) if key == "bits" else float(value)
            except ValueError:
                want = "an integer" if key == "bits" else "a number"
                raise ValueError(
                    f"noise spec {text!r}: {key} must be {want} (got {value!r})"
                ) from None
        if kind == "gaussian" and "mu" not in kwargs:
            raise ValueError(f"noise spec {text!r}: gaussian needs a level, e.g. gaussian:0.01")
        try:
            return cls(kind=kind, **kwargs)  # type: ignore[arg-type]
        except ValueError as exc:
            raise ValueError(f"noise spec {text!r}: {exc}") from None

    def to_text(self) -> str:
        """The CLI string that :meth:`parse` reads back to an equal spec."""
        if self.kind == "none":
            return "none"
        if self.kind == "gaussian":
            return f"gaussian:{self.mu!r}"
        return "camera:" + ",".join(f"{n}={getattr(self, n)!r}" for n in self._PARAMS["camera"])


# --------------------------------------------------------------------------------------------
# the paper's noise levels and the one seeding rule (owned by lftrain's refactor, issue 14)

def seed_sequence(seed: int, *key: int) -> np.random.SeedSequence:
    """The one seeding rule: ``SeedSequence(seed, spawn_key=key)``.

    Every random stream of a run is a function of the run's seed and a key of integers only, so
    it does not depend on what ran before it or in which process: ``lfsim render``'s particle
    field, render and noise of sample i (key ``(i, stream)``, :func:`lfsim.data.dataset.seed_for`),
    lftrain's augmentation noise (key ``(epoch, id)``) and ``lftrain evaluate``'s noisy images
    (key ``(id, round(mu * 1e6))``).
    """
    return np.random.SeedSequence(int(seed), spawn_key=tuple(int(k) for k in key))


def rng_for(seed: int, *key: int) -> np.random.Generator:
    """A generator of the stream ``(seed, key)`` (:func:`seed_sequence`)."""
    return np.random.default_rng(seed_sequence(seed, *key))
