"""Disc life from the audio alone: friction work, predicted sharpness and μ, a replace flag.

No Zenoh here (the audio service's adapter is in :mod:`afrg_audio.service`; the fit from an
F/T-labelled collection is ``afrg disc fit``, :mod:`afrg_stack.disc`). docs/audio.md, "Disc life".

Two things the microphone hears tell how worn the disc is:

* **the friction work.** The tool's rotation frequency ``f`` (the PSD frame's peak,
  :func:`afrg_shared.spectrum.peak_frequency`) drops from its free speed ``f0`` in proportion to
  the load torque on a universal motor's (linearised) curve: ``tau = k_tau (f0 - f) / f0``, so
  the friction power is ``P = tau 2 pi f`` and the work ``W = sum P dt``. ``k_tau`` (N·m: the
  motor's stall torque over its no-load speed, plus its viscous friction, times ``f0``) is
  fitted from the collection's F/T force and the truth's μ. The disc dulls with friction work,
  ``s = exp(-W theta)`` with ``theta = 1 / W_wear`` of the material (fitted; the disc units vary
  by ±30 % around it);
* **a wear indicator beyond the pitch.** Glazed wear flats make the grinding noise rub and
  stick-slip intermittently: the envelope of the broadband noise above the PSD band
  (``band_lo_hz``-``band_hi_hz``) grows bursty. Per ``window_s`` of loaded audio: the standard
  deviation of the log energy of ``sub_block_s`` sub-blocks (burstiness), their mean log energy (noise
  floor) and the mean speed drop (load); a least-squares line on these features, fitted on the
  collection's truth, predicts ``ln s``. Each such window updates the disc's own ``theta`` with a
  scalar Kalman filter (measurement ``ln s = -W theta``, prior ``theta = 1 / W_wear`` with the
  fitted unit spread), so a disc that wears faster than the material's mean is seen as such.
  A material on which the indicator explains little of the variance (``min_indicator_r2``) runs
  on the work alone.

``life_used = ln s / ln end_sharpness`` (1 when the predicted sharpness reaches
``end_sharpness``); the replace flag rises at ``replace_at_life`` and stays up until
:meth:`DiscLifeTracker.reset` (a new disc). ``mu = mu_worn + (mu_new - mu_worn) s`` (fitted).
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from afrg_shared.config import ConfigError, setting

from .free_speed import ReferencedEncoder

MATERIALS = ("sus304", "aa6061")
#: wear-model file format
FORMAT = "afrg-disc-wear-model"
FORMAT_VERSION = 1
#: features of one indicator window, in the order of :attr:`MaterialWear.indicator_coef` after the intercept
FEATURES = ("burstiness", "log_energy", "drop")


@dataclass(frozen=True)
class DiscLifeSettings:
    """The ``[audio.disc_life]`` section."""

    enabled: bool = setting(False, help="track the disc's life and publish it on tool/disc")
    model: str = setting("", help="wear-model JSON (afrg disc fit); empty = the shipped one")
    material: str = setting("sus304", choices=MATERIALS, help="the material being ground (selects the wear model)")
    free_speed_hz: float = setting(577.6, lo=1.0, hi=20000.0,
                                   help="tool free speed (Hz) used while no measured reference is published")
    end_sharpness: float = setting(0.3, lo=0.01, hi=0.99, help="predicted sharpness at which life_used = 1")
    replace_at_life: float = setting(0.7, lo=0.05, hi=10.0, help="life_used (fraction) at which the replace flag rises")
    contact_drop: float = setting(0.01, lo=0.0, hi=0.5,
                                  help="relative speed drop (f0 - f) / f0 above which the tool is loaded")
    window_s: float = setting(0.5, lo=0.05, hi=10.0, help="loaded audio per wear-indicator window (s)")
    min_indicator_r2: float = setting(0.5, lo=0.0, hi=1.0,
                                      help="use the spectral indicator only where its fit explained this share")
    min_work_j: float = setting(200.0, lo=0.0, hi=1e9,
                                help="friction work (J) before indicator windows update the wear rate")
    publish_period_s: float = setting(0.1, lo=0.0, hi=60.0, help="DiscState at most this often (0: every period)")


@dataclass(frozen=True)
class MaterialWear:
    """The fitted wear model of one material (see the module docstring); units in the names."""

    torque_k_nm: float  # load torque per relative speed drop
    wear_work_j: float  # W_wear: s = exp(-W / W_wear)
    wear_work_rel_sigma: float  # spread of W_wear between disc units (log sigma)
    mu_new: float
    mu_worn: float
    band_lo_hz: float = 2000.0
    band_hi_hz: float = 12000.0
    sub_block_s: float = 0.001
    indicator_coef: tuple[float, ...] = ()  # intercept, then one per FEATURES; () = no indicator
    indicator_sigma: float = 1.0  # residual std of ln s
    indicator_r2: float = 0.0
    fit: dict = field(default_factory=dict)  # what it was fitted on, and the fit's figures

    def mu(self, sharpness: float) -> float:
        return self.mu_worn + (self.mu_new - self.mu_worn) * sharpness


@dataclass(frozen=True)
class WearModel:
    materials: dict  # name -> MaterialWear

    def material(self, name: str) -> MaterialWear:
        if name not in self.materials:
            raise ConfigError(f"audio.disc_life.material = {name!r}: the wear model has only "
                              f"{sorted(self.materials)}")
        return self.materials[name]

    def save(self, path: str | Path) -> None:
        data = {"format": FORMAT, "format_version": FORMAT_VERSION,
                "materials": {k: {**asdict(m), "indicator_coef": list(m.indicator_coef)}
                              for k, m in self.materials.items()}}
        Path(path).write_text(json.dumps(data, indent=2))

    @staticmethod
    def load(path: str | Path) -> "WearModel":
        p = Path(path)
        try:
            data = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"wear model {p}: {exc}") from None
        if data.get("format") != FORMAT or data.get("format_version") != FORMAT_VERSION:
            raise ConfigError(f"wear model {p} is not an {FORMAT} v{FORMAT_VERSION} file")
        mats = {}
        for name, m in data["materials"].items():
            m = dict(m)
            m["indicator_coef"] = tuple(float(c) for c in m.get("indicator_coef", ()))
            mats[name] = MaterialWear(**m)
        return WearModel(mats)


def default_model_path() -> Path:
    return Path(__file__).resolve().parent / "models" / "disc_wear.json"


def load_wear_model(settings: DiscLifeSettings) -> WearModel:
    return WearModel.load(settings.model or default_model_path())


class BandEnvelope:
    """Energy of the audio's ``lo``-``hi`` band in sub-blocks of ``sub_s`` (one rfft per block)."""

    def __init__(self, sample_rate_hz: float, lo_hz: float, hi_hz: float, sub_s: float = 0.001) -> None:
        self.fs = float(sample_rate_hz)
        self.lo, self.hi = lo_hz, hi_hz
        self.sub = max(8, int(round(sub_s * self.fs)))
        self._mask_n = -1
        self._mask = np.zeros(0)

    def energies(self, samples: np.ndarray) -> np.ndarray:
        x = np.asarray(samples, dtype=np.float64)
        n = (x.size // self.sub) * self.sub
        if n == 0:
            return np.zeros(0)
        if n != self._mask_n:
            f = np.fft.rfftfreq(n, 1.0 / self.fs)
            self._mask, self._mask_n = ((f >= self.lo) & (f <= self.hi)).astype(np.float64), n
        y = np.fft.irfft(np.fft.rfft(x[:n]) * self._mask, n)
        return np.mean((y * y).reshape(-1, self.sub), axis=1)


def window_features(energies: np.ndarray, drops: np.ndarray) -> np.ndarray:
    """:data:`FEATURES` of one window: std and mean of the log sub-block energies, mean drop."""
    le = np.log(np.maximum(energies, 1e-20))
    return np.array([float(np.std(le)), float(np.mean(le)), float(np.mean(drops))])


def indicator_ln_sharpness(wear: MaterialWear, features: np.ndarray) -> float:
    c = np.asarray(wear.indicator_coef, dtype=np.float64)
    return float(min(0.0, max(math.log(0.01), c[0] + c[1:] @ features)))


def load_power_w(wear: MaterialWear, peak_hz: float, free_hz: float, contact_drop: float) -> tuple[float, float]:
    """(relative speed drop, friction power W) at rotation ``peak_hz``; 0 W while not loaded."""
    drop = (free_hz - peak_hz) / free_hz if free_hz > 0 else 0.0
    if not drop > contact_drop or not peak_hz > 0:
        return drop, 0.0
    return drop, wear.torque_k_nm * drop * 2.0 * math.pi * peak_hz


def frames_free_speed_hz(encoder) -> float | None:
    """The free speed the frames' peaks are to be compared with: with the PSD relative to the
    free speed (a ``ReferencedEncoder`` that corrects) the peaks are in the nominal tool's terms,
    so ``nominal_hz``; else the measured reference, or None before one. The audio service and
    the in-process cell both ask this, so they compute the same speed drop."""
    if not isinstance(encoder, ReferencedEncoder):
        return None  # the plain encoder measures no reference
    if encoder.settings.measure and encoder.settings.correct:
        return float(encoder.settings.nominal_hz)
    return encoder.reference.hz if encoder.reference is not None else None


@dataclass(frozen=True)
class DiscEstimate:
    """What the tracker publishes (as :class:`afrg_shared.messages.DiscState`)."""

    tick: int
    t_s: float
    life_used: float
    sharpness: float
    mu_predicted: float
    mu_new: float
    friction_work_j: float
    replace: bool
    material: str
    spectral_windows: int


class DiscLifeTracker:
    """The disc's state from the audio, one control period at a time (see the module docstring)."""

    def __init__(self, settings: DiscLifeSettings, wear: MaterialWear, sample_rate_hz: float) -> None:
        self.settings = settings
        self.wear = wear
        self.fs = float(sample_rate_hz)
        self.band = BandEnvelope(sample_rate_hz, wear.band_lo_hz, wear.band_hi_hz, wear.sub_block_s)
        self.use_indicator = bool(wear.indicator_coef) and wear.indicator_r2 >= settings.min_indicator_r2
        self.reset()

    def reset(self) -> None:
        """A new disc: no work done, the material's mean wear rate."""
        self.work_j = 0.0
        self.theta = 1.0 / self.wear.wear_work_j
        self.theta_var = (self.wear.wear_work_rel_sigma * self.theta) ** 2
        self.replace = False
        self.windows = 0
        self._energies: list[np.ndarray] = []
        self._drops: list[float] = []
        self._window_n = int(round(self.settings.window_s * self.fs / self.band.sub))
        self._last_pub_t = -math.inf
        self.last: DiscEstimate | None = None

    @property
    def ln_sharpness(self) -> float:
        return -self.work_j * self.theta

    def estimate(self, tick: int, t_s: float) -> DiscEstimate:
        ln_s = self.ln_sharpness
        s = math.exp(ln_s)
        life = ln_s / math.log(self.settings.end_sharpness)
        if life >= self.settings.replace_at_life:
            self.replace = True
        return DiscEstimate(tick=tick, t_s=t_s, life_used=max(0.0, life), sharpness=min(1.0, s),
                            mu_predicted=self.wear.mu(s), mu_new=self.wear.mu(1.0), friction_work_j=self.work_j,
                            replace=self.replace, material=self.settings.material, spectral_windows=self.windows)

    def step(self, tick: int, t_s: float, peak_hz: float | None, samples: np.ndarray,
             free_hz: float | None = None) -> DiscEstimate | None:
        """One control period: the PSD frame's rotation peak (None: no frame), its audio block
        and the tool's free speed (None: ``free_speed_hz``). Returns an estimate when one is due
        (every ``publish_period_s``, and whenever the replace flag rises)."""
        st = self.settings
        f0 = free_hz if free_hz else st.free_speed_hz
        dt = np.asarray(samples).size / self.fs
        was = self.replace
        if peak_hz is not None:
            drop, power = load_power_w(self.wear, peak_hz, f0, st.contact_drop)
            self.work_j += power * dt
            if power > 0.0 and self.use_indicator:
                self._energies.append(self.band.energies(samples))
                self._drops.append(drop)
                if sum(e.size for e in self._energies) >= self._window_n:
                    self._indicator_window()
        est = self.estimate(tick, t_s)
        self.last = est
        if est.replace != was or t_s - self._last_pub_t >= st.publish_period_s - 1e-9:
            self._last_pub_t = t_s
            return est
        return None

    def _indicator_window(self) -> None:
        energies = np.concatenate(self._energies)
        drops = np.asarray(self._drops)
        self._energies, self._drops = [], []
        if self.work_j < self.settings.min_work_j:
            return
        y = indicator_ln_sharpness(self.wear, window_features(energies, drops))
        h = -self.work_j  # ln s = h * theta
        r = self.wear.indicator_sigma ** 2
        gain = self.theta_var * h / (h * h * self.theta_var + r)
        self.theta = max(1e-12, self.theta + gain * (y - h * self.theta))
        self.theta_var *= max(0.0, 1.0 - gain * h)
        self.windows += 1


__all__ = ["DiscLifeSettings", "MaterialWear", "WearModel", "DiscLifeTracker", "DiscEstimate", "BandEnvelope",
           "window_features", "indicator_ln_sharpness", "load_power_w", "load_wear_model", "default_model_path",
           "FEATURES", "MATERIALS"]
