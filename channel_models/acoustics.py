"""Acoustic link budget: Thorp absorption, ambient noise, SNR; bit and packet errors.

Levels are in dB re 1 µPa (source level at 1 m, received level) or dB re 1 µPa²/Hz
(noise power spectral density); frequencies in kHz, distances in m. Formulas follow
Stojanovic & Preisig, "Underwater acoustic communication channels: propagation models
and statistical characterization", IEEE Commun. Mag. 2009 (after Stojanovic 2007):

* transmission loss ``TL(d) = k · 10 log10(d) + (d / 1000) · α(f)`` (dB), ``d >= 1 m``;
* Thorp absorption (dB/km, f in kHz)
  ``α(f) = 0.11 f²/(1 + f²) + 44 f²/(4100 + f²) + 2.75e-4 f² + 0.003``;
* ambient noise PSD, the sum in linear units of (dB re 1 µPa²/Hz, f in kHz)::

      turbulence  17 - 30 log10 f
      shipping    40 + 20 (s - 0.5) + 26 log10 f - 60 log10(f + 0.03)
      wind        50 + 7.5 √w + 20 log10 f - 40 log10(f + 0.4)
      thermal     -15 + 20 log10 f

  with shipping activity ``s`` in [0, 1] and wind speed ``w`` (m/s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from channel_models.checks import finite_float, int_in
from channel_models.timing import positive_float

__all__ = [
    "LinkBudget",
    "ber_bpsk",
    "noise_components_db",
    "noise_psd_db",
    "packet_error",
    "thorp_absorption_db_per_km",
]


def thorp_absorption_db_per_km(frequency_khz: float) -> float:
    """Thorp's absorption coefficient α(f) (dB/km) at ``frequency_khz`` (kHz > 0)."""
    f = positive_float("frequency_khz", frequency_khz)
    return _thorp(f)


def _thorp(f: float) -> float:
    f2 = f * f
    return 0.11 * f2 / (1.0 + f2) + 44.0 * f2 / (4100.0 + f2) + 2.75e-4 * f2 + 0.003


def noise_components_db(
    frequency_khz: float, shipping: float = 0.5, wind_mps: float = 5.0
) -> tuple[float, float, float, float]:
    """Ambient noise PSDs (dB re 1 µPa²/Hz): (turbulence, shipping, wind, thermal).

    ``frequency_khz`` > 0 (kHz), ``shipping`` in [0, 1], ``wind_mps`` >= 0 (m/s).
    """
    f = positive_float("frequency_khz", frequency_khz)
    s = finite_float("shipping", shipping, low=0.0, high=1.0)
    w = finite_float("wind_mps", wind_mps, low=0.0)
    lf = math.log10(f)
    return (
        17.0 - 30.0 * lf,
        40.0 + 20.0 * (s - 0.5) + 26.0 * lf - 60.0 * math.log10(f + 0.03),
        50.0 + 7.5 * math.sqrt(w) + 20.0 * lf - 40.0 * math.log10(f + 0.4),
        -15.0 + 20.0 * lf,
    )


def noise_psd_db(frequency_khz: float, shipping: float = 0.5, wind_mps: float = 5.0) -> float:
    """Total ambient noise PSD ``10 log10 N(f)`` (dB re 1 µPa²/Hz): the four summed."""
    parts = noise_components_db(frequency_khz, shipping, wind_mps)
    return 10.0 * math.log10(math.fsum(math.pow(10.0, p / 10.0) for p in parts))


def ber_bpsk(ebn0_linear: float) -> float:
    """BPSK bit error rate ``Q(√(2x)) = erfc(√x) / 2`` for ``x = Eb/N0`` (linear, >= 0)."""
    x = finite_float("ebn0_linear", ebn0_linear, low=0.0)
    return 0.5 * math.erfc(math.sqrt(x))


def packet_error(ber: float, bits: int) -> float:
    """Packet error probability ``1 - (1 - ber)^bits`` of ``bits`` independent bits.

    Computed as ``-expm1(bits · log1p(-ber))``, accurate for tiny ``ber``. ``ber`` in
    [0, 1], ``bits`` an int >= 0.
    """
    b = finite_float("ber", ber, low=0.0, high=1.0)
    n = int_in("bits", bits, low=0)
    return _packet_error(b, n)


def _packet_error(ber: float, bits: int) -> float:
    if bits == 0 or ber <= 0.0:
        return 0.0
    if ber >= 1.0:
        return 1.0
    return -math.expm1(bits * math.log1p(-ber))


@dataclass(frozen=True)
class LinkBudget:
    """Passive sonar equation for one frequency band: ``SNR(d) = SL - TL(d) - NL``.

    Parameters:

    * ``source_level_db``: SL, dB re 1 µPa at 1 m (finite);
    * ``frequency_khz``: centre frequency f, kHz (> 0), used for α(f) and N(f);
    * ``bandwidth_hz``: receiver bandwidth B, Hz (> 0);
    * ``spreading_k``: geometric spreading exponent k in [1, 2] (1 cylindrical,
      1.5 "practical", 2 spherical);
    * ``shipping``: shipping activity s in [0, 1]; ``wind_mps``: wind speed w, m/s >= 0.

    Derived (read-only): ``absorption_db_per_km`` = α(f); ``noise_level_db`` =
    ``NL = 10 log10 N(f) + 10 log10 B`` (dB re 1 µPa²), i.e. the noise PSD at the centre
    frequency taken as flat over the band.
    """

    source_level_db: float = 185.0
    frequency_khz: float = 10.0
    bandwidth_hz: float = 4000.0
    spreading_k: float = 1.5
    shipping: float = 0.5
    wind_mps: float = 5.0
    absorption_db_per_km: float = field(init=False, compare=False, default=0.0)
    noise_level_db: float = field(init=False, compare=False, default=0.0)

    def __post_init__(self) -> None:
        values = {
            "source_level_db": finite_float("source_level_db", self.source_level_db),
            "frequency_khz": positive_float("frequency_khz", self.frequency_khz),
            "bandwidth_hz": positive_float("bandwidth_hz", self.bandwidth_hz),
            "spreading_k": finite_float("spreading_k", self.spreading_k, low=1.0, high=2.0),
            "shipping": finite_float("shipping", self.shipping, low=0.0, high=1.0),
            "wind_mps": finite_float("wind_mps", self.wind_mps, low=0.0),
        }
        for name, value in values.items():
            object.__setattr__(self, name, value)
        nl = noise_psd_db(self.frequency_khz, self.shipping, self.wind_mps)
        object.__setattr__(self, "absorption_db_per_km", _thorp(self.frequency_khz))
        object.__setattr__(self, "noise_level_db", nl + 10.0 * math.log10(self.bandwidth_hz))

    def transmission_loss_db(self, distance_m: float) -> float:
        """TL (dB) over ``distance_m`` (m >= 0, clamped to >= 1 m); > 0 for any d."""
        return self._tl(finite_float("distance_m", distance_m, low=0.0))

    def received_level_db(self, distance_m: float) -> float:
        """Received level ``SL - TL(d)`` (dB re 1 µPa) at ``distance_m`` (m >= 0)."""
        return self.source_level_db - self._tl(finite_float("distance_m", distance_m, low=0.0))

    def snr_db(self, distance_m: float) -> float:
        """``SNR(d) = SL - TL(d) - NL`` (dB) in the band at ``distance_m`` (m >= 0)."""
        return self.received_level_db(distance_m) - self.noise_level_db

    def ebn0_linear(self, distance_m: float, bitrate_bps: float) -> float:
        """Plain Eb/N0 (linear) ``SNR · B / R`` at ``distance_m`` and ``bitrate_bps``."""
        rate = positive_float("bitrate_bps", bitrate_bps)
        return math.pow(10.0, self.snr_db(distance_m) / 10.0) * self.bandwidth_hz / rate

    def _tl(self, distance_m: float) -> float:
        d = distance_m if distance_m > 1.0 else 1.0
        return self.spreading_k * 10.0 * math.log10(d) + d * 1e-3 * self.absorption_db_per_km
