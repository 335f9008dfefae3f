"""rhinous.acquisition: pulser-receiver and sensor I/O, simulated devices, crash-safe recording.

Drivers (pyserial / pyusb), the simulated pulser-receiver built on
``ultrasound.simulate``, the journal + HDF5 recorder and readers will live here
(see the acquisition issue). It may import ``ultrasound``; never ``fusion``.
"""

__all__: list[str] = []
