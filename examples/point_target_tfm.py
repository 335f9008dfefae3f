"""Image a point scatterer with the total focusing method and measure its point-spread function.

Run:  python examples/point_target_tfm.py   (writes point_target_tfm.png next to where you run it)
"""

import numpy as np

from ultrasound.array import load_probe
from ultrasound.imaging import tfm
from ultrasound.medium import sound_speed_water
from ultrasound.quality import point_spread
from ultrasound.signal import log_compress
from ultrasound.simulate import ReceiveWindow, full_matrix

c = sound_speed_water(20.0)                      # m/s
array = load_probe("rhinous-dual-8mhz").upper    # the robot sensor's X-Y plane sub-array
fs = 64e6                                        # Hz
target = [0.025, 0.001, array.origin[2]]         # x (range), y (lateral), z, in m

fmc = full_matrix(array, [target], window=ReceiveWindow(c, fs, 2400), snr_db=30.0, rng=1)

lam = c / array.f0
lateral = np.arange(-5e-3, 7e-3, lam / 8)
depth = np.arange(22e-3, 28e-3, lam / 8)
grid = array.plane_grid(lateral, depth)          # (n_depth, n_lateral, 3) points in m
envelope = tfm(fmc, array, grid, c=c, fs=fs, envelope=True)

psf = point_spread(envelope, lateral, depth)
print(f"peak at lateral {psf['lateral'] * 1e3:.3f} mm, depth {psf['depth'] * 1e3:.3f} mm "
      f"(truth 1.000, 25.000)")
print(f"-6 dB widths: lateral {psf['lateral_width'] * 1e3:.3f} mm "
      f"(lambda z / D = {lam * 0.025 / array.aperture * 1e3:.3f} mm), axial {psf['axial_width'] * 1e3:.3f} mm")

if __name__ == "__main__":
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.imshow(log_compress(envelope, 40.0), cmap="gray", aspect="equal",
               extent=(lateral[0] * 1e3, lateral[-1] * 1e3, depth[-1] * 1e3, depth[0] * 1e3))
    plt.xlabel("lateral (mm)")
    plt.ylabel("range (mm)")
    plt.colorbar(label="dB")
    plt.savefig("point_target_tfm.png", dpi=100)
    print("wrote point_target_tfm.png")
