"""ADIS16405 burst codec (thesis-notes §4): 12 words → values, and values → words.

Burst order (registers 0x02…0x18): SUPPLY_OUT, XGYRO, YGYRO, ZGYRO, XACCL, YACCL, ZACCL,
XMAGN, YMAGN, ZMAGN, TEMP, AUX_ADC. Each word: bit 15 = ND (new data), bit 14 = EA (alarm),
then the value: gyro/accel/mag 14-bit two's complement, TEMP 12-bit two's complement
(0 = 25 °C), SUPPLY 14-bit unsigned, AUX_ADC 12-bit unsigned.

Units out: gyro rad/s, accel m/s² (specific force), mag gauss, temp °C, supply and AUX volts.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from triax.conventions import GRAVITY_M_S2

N_WORDS = 12
WORD_NAMES = ("SUPPLY_OUT", "XGYRO_OUT", "YGYRO_OUT", "ZGYRO_OUT", "XACCL_OUT", "YACCL_OUT",
              "ZACCL_OUT", "XMAGN_OUT", "YMAGN_OUT", "ZMAGN_OUT", "TEMP_OUT", "AUX_ADC")
BURST_COMMAND = 0x3E00
ND_BIT = 0x8000
EA_BIT = 0x4000

#: Gyro scale (°/s per LSB) by dynamic range setting (SENS_AVG), in °/s.
GYRO_SCALE_DPS_BY_RANGE = {300: 0.05, 150: 0.025, 75: 0.0125}
ACCEL_SCALE_DATASHEET_MG = 3.33
ACCEL_SCALE_THESIS_MG = 10.0


@dataclass(frozen=True)
class AdisScales:
    """Scale factors per LSB. Defaults: datasheet values, gyro at ±300 °/s.

    The thesis's table 3.2 gives 10 mg for the accelerometer (``accel_mg=10.0``); the
    ADIS16400/05 datasheet and the Linux driver use 3.33 mg, the default here.
    """

    supply_mv: float = 2.418
    gyro_dps: float = 0.05
    accel_mg: float = ACCEL_SCALE_DATASHEET_MG
    mag_mgauss: float = 0.5
    temp_c: float = 0.14
    aux_mv: float = 0.806

    @classmethod
    def for_range(cls, gyro_range_dps: int = 300, accel_mg: float = ACCEL_SCALE_DATASHEET_MG,
                  ) -> AdisScales:
        try:
            gyro = GYRO_SCALE_DPS_BY_RANGE[int(gyro_range_dps)]
        except KeyError:
            raise ValueError(f"gyro range must be one of {sorted(GYRO_SCALE_DPS_BY_RANGE)} "
                             f"°/s, not {gyro_range_dps}") from None
        return cls(gyro_dps=gyro, accel_mg=accel_mg)

    # per-LSB in output units
    @property
    def gyro_rad_s(self) -> float:
        return np.deg2rad(self.gyro_dps)

    @property
    def accel_m_s2(self) -> float:
        return self.accel_mg * 1e-3 * GRAVITY_M_S2

    @property
    def mag_gauss(self) -> float:
        return self.mag_mgauss * 1e-3


DEFAULT_SCALES = AdisScales()


@dataclass(frozen=True)
class AdisReading:
    """One decoded burst."""

    supply_v: float
    gyr_rad_s: np.ndarray  # (3,)
    acc_m_s2: np.ndarray  # (3,)
    mag_gauss: np.ndarray  # (3,)
    temp_c: float
    aux_adc_v: float
    nd_mask: int  # bit i = ND of word i
    ea_mask: int  # bit i = EA of word i

    @property
    def stale(self) -> bool:
        """Some word had ND = 0."""
        return self.nd_mask != 0xFFF

    @property
    def alarm(self) -> bool:
        return self.ea_mask != 0


def decode_burst(words, scales: AdisScales = DEFAULT_SCALES) -> AdisReading:
    """12 unsigned 16-bit words → :class:`AdisReading`. Raises ValueError on a wrong count."""
    w = np.asarray([int(x) & 0xFFFF for x in words], dtype=np.int64)
    if w.shape != (N_WORDS,):
        raise ValueError(f"an ADIS16405 burst has {N_WORDS} words, got {w.size}")
    return decode_bursts(w[None, :], scales)[0]


def _sign_extend(v: np.ndarray, bits: int) -> np.ndarray:
    """Two's complement of the low ``bits`` bits (already masked)."""
    return v - ((v & (1 << (bits - 1))) << 1)


_BIT = 1 << np.arange(N_WORDS)


def decode_bursts(words: np.ndarray, scales: AdisScales = DEFAULT_SCALES) -> list[AdisReading]:
    """(N, 12) unsigned 16-bit words → N :class:`AdisReading`, decoded together (few array
    operations per call, whatever N: a read of one burst costs little more than its call)."""
    w = np.asarray(words, dtype=np.int64) & 0xFFFF
    nd = (((w & ND_BIT) != 0) @ _BIT).tolist()
    ea = (((w & EA_BIT) != 0) @ _BIT).tolist()
    vec = _sign_extend(w[:, 1:10] & 0x3FFF, 14) * np.repeat(
        [scales.gyro_rad_s, scales.accel_m_s2, scales.mag_gauss], 3)
    supply = ((w[:, 0] & 0x3FFF) * (scales.supply_mv * 1e-3)).tolist()
    temp = (25.0 + _sign_extend(w[:, 10] & 0x0FFF, 12) * scales.temp_c).tolist()
    aux = ((w[:, 11] & 0x0FFF) * (scales.aux_mv * 1e-3)).tolist()
    return [AdisReading(supply_v=supply[i], gyr_rad_s=v[0:3], acc_m_s2=v[3:6],
                        mag_gauss=v[6:9], temp_c=temp[i], aux_adc_v=aux[i], nd_mask=nd[i],
                        ea_mask=ea[i])
            for i, v in enumerate(vec)]


def _signed_fields(values, lsb: float, bits: int) -> np.ndarray:
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    n = np.clip(np.rint(np.asarray(values, dtype=float) / lsb), lo, hi).astype(np.int64)
    return n & ((1 << bits) - 1)


def _unsigned_fields(values, lsb: float, bits: int) -> np.ndarray:
    return np.clip(np.rint(np.asarray(values, dtype=float) / lsb), 0,
                   (1 << bits) - 1).astype(np.int64)


def _mask_bits(flag, n: int) -> np.ndarray:
    """bool → all words; int or (N,) ints → 12-bit masks. → (N, 12) 0/1."""
    if flag is True or flag is False:
        m = np.full(n, 0xFFF if flag else 0, dtype=np.int64)
    else:
        m = np.broadcast_to(np.asarray(flag, dtype=np.int64), (n,))
    return (m[:, None] >> np.arange(N_WORDS)) & 1


def encode_bursts(gyr_rad_s, acc_m_s2, mag_gauss, temp_c=25.0, supply_v=5.0, aux_adc_v=0.0,
                  *, nd=True, ea=False, scales: AdisScales = DEFAULT_SCALES) -> np.ndarray:
    """Vectorised :func:`encode_burst`: (N, 3) arrays → (N, 12) words (int64 holding u16)."""
    g = np.atleast_2d(np.asarray(gyr_rad_s, dtype=float))
    n = g.shape[0]
    words = np.empty((n, N_WORDS), dtype=np.int64)
    words[:, 0] = _unsigned_fields(np.broadcast_to(supply_v, (n,)), scales.supply_mv * 1e-3, 14)
    words[:, 1:4] = _signed_fields(g, scales.gyro_rad_s, 14)
    words[:, 4:7] = _signed_fields(np.atleast_2d(acc_m_s2), scales.accel_m_s2, 14)
    words[:, 7:10] = _signed_fields(np.atleast_2d(mag_gauss), scales.mag_gauss, 14)
    words[:, 10] = _signed_fields(np.broadcast_to(temp_c, (n,)) - 25.0, scales.temp_c, 12)
    words[:, 11] = _unsigned_fields(np.broadcast_to(aux_adc_v, (n,)), scales.aux_mv * 1e-3, 12)
    words |= _mask_bits(nd, n) * ND_BIT | _mask_bits(ea, n) * EA_BIT
    return words


def encode_burst(gyr_rad_s, acc_m_s2, mag_gauss, temp_c: float = 25.0, supply_v: float = 5.0,
                 aux_adc_v: float = 0.0, *, nd: bool | int = True, ea: bool | int = False,
                 scales: AdisScales = DEFAULT_SCALES) -> list[int]:
    """Values → 12 burst words (rounded to the nearest LSB, saturated at the field's range).

    ``nd``/``ea``: a bool for all words, or a 12-bit mask (bit i = word i).
    """
    w = encode_bursts(np.reshape(gyr_rad_s, (1, 3)), np.reshape(acc_m_s2, (1, 3)),
                      np.reshape(mag_gauss, (1, 3)), temp_c, supply_v, aux_adc_v,
                      nd=nd, ea=ea, scales=scales)
    return [int(x) for x in w[0]]


def quantisation_lsb(scales: AdisScales = DEFAULT_SCALES) -> dict[str, float]:
    """One LSB of each output, in output units (tests compare within half of this)."""
    return {"gyr_rad_s": scales.gyro_rad_s, "acc_m_s2": scales.accel_m_s2,
            "mag_gauss": scales.mag_gauss, "temp_c": scales.temp_c,
            "supply_v": scales.supply_mv * 1e-3, "aux_adc_v": scales.aux_mv * 1e-3}
