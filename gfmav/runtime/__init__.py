"""The live formation controller: one agent per vehicle (MAVLink to the autopilot, Zenoh to
the neighbours), the run supervisor and the demo. Everything is asyncio at the edge; the
control law is :mod:`gfmav.core.sampled`, the same code the offline twin runs.
"""
