"""rhinous.robots: motor-controller drivers, base / winch / rotation-unit / arm control, camera-side methods.

Talks to hardware through the transports of ``acquisition``; publishes pose,
depth and angle streams that ``fusion`` consumes (see the robots and camera-side issues).
"""

__all__: list[str] = []
