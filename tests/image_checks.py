"""Image comparison shared by the dataset-format tests."""
import numpy as np

# Decoded images are compared by the PSNR of their BT.601 luma, not of RGB: the toy images are i.i.d. noise and the
# writers' JPEG (OpenCV, q95) subsamples chroma 4:2:0, so even a correct round trip has RGB PSNR ~12.5 dB, whereas
# luma (stored at full resolution) measures 41.7-42.4 dB. A BGR/RGB swap drops it to <= 32.9 dB, another camera's
# image to <= 11.6 dB, so the bound sits a few dB below the measured minimum.
MIN_LUMA_PSNR = 38.0


def luma_psnr(a: np.ndarray, b: np.ndarray) -> float:
    """PSNR in dB of the luma of two ``[H, W, 3]`` uint8 RGB images (peak 255)."""
    assert a.shape == b.shape and a.dtype == b.dtype == np.uint8, (a.shape, a.dtype, b.shape, b.dtype)
    w = np.array([0.299, 0.587, 0.114])
    mse = float(np.mean((a.astype(np.float64) @ w - b.astype(np.float64) @ w) ** 2))
    return float("inf") if mse == 0 else 10.0 * np.log10(255.0 ** 2 / mse)
