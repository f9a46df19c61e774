"""The camera sensor: light on a pixel -> noisy, quantised digital number."""

from __future__ import annotations

import numpy as np

FULL_WELL_E = 10000.0   # electrons at full scale: shot noise sigma = sqrt(signal electrons)
READ_NOISE_DN8 = 0.5    # read noise, DN at 8 bits (scaled with the bit depth)


ENCODINGS = ("linear", "srgb")


def srgb_encode(linear: np.ndarray) -> np.ndarray:
    """The sRGB transfer curve (IEC 61966-2-1) of levels in [0, 1], in place (float32)."""
    toe = linear <= 0.0031308
    lin_part = linear[toe] * np.float32(12.92)
    np.power(linear, np.float32(1 / 2.4), out=linear)
    linear *= np.float32(1.055)
    linear -= np.float32(0.055)
    linear[toe] = lin_part
    return linear


def expose(radiance, rng: np.random.Generator, noise: float = 1.0, bit_depth: int = 8,
           encoding: str = "linear") -> np.ndarray:
    """Digitise the light that reaches the pixels.

    Parameters
    ----------
    radiance : ndarray of float
        Light per pixel in units of full scale (1.0 = saturation); any shape.
    rng : numpy.random.Generator
        Source of the noise (one standard normal per pixel; none drawn when ``noise`` is 0).
    noise : float
        Noise scale: 0 none; 1 the shot noise of a 10 000 e- full well plus 0.5 DN read noise.
    bit_depth : int
        8 or 16.
    encoding : str
        What the camera writes: ``"linear"``, the sensor's levels, or ``"srgb"``, those levels
        through the sRGB curve (as cameras with gamma on and many renderers write them).

    Returns
    -------
    image : ndarray of uint8 or uint16, shape of ``radiance``
        Rounded and clipped to the sensor's range.
    """
    full = 255.0 if bit_depth == 8 else 65535.0
    # In place, on one float32 buffer: this runs on every pixel of every frame.
    dn = np.multiply(np.asarray(radiance, np.float32), np.float32(full), dtype=np.float32)
    np.maximum(dn, 0.0, out=dn)
    if noise > 0:
        read = np.float32(READ_NOISE_DN8 * full / 255.0)
        sigma = dn * np.float32(full / FULL_WELL_E)
        sigma += read * read
        np.sqrt(sigma, out=sigma)
        sigma *= np.float32(noise)
        sigma *= rng.standard_normal(dn.shape, dtype=np.float32)
        dn += sigma
    np.clip(dn, 0.0, full, out=dn)
    if encoding == "srgb":
        dn /= np.float32(full)
        srgb_encode(dn)
        dn *= np.float32(full)
    elif encoding != "linear":
        raise ValueError(f"encoding must be one of {ENCODINGS}, got {encoding!r}")
    np.rint(dn, out=dn)
    return dn.astype(np.uint8 if bit_depth == 8 else np.uint16)
