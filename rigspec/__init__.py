"""Facts about the physical rig that the simulator and the application share.

Standard library and numpy only; imports nothing first-party, so both ``drivers.sim``
(which simulates the rig) and ``grainctl`` (which runs it) may import it:

- :mod:`rigspec.obstacles`: the real obstacles' catalogue (shapes, masses, poses).
- :mod:`rigspec.tank`: the tank's size and the gantry-to-slope transform.
- :mod:`rigspec.grid`: the action grid, the gantry positions the policy chooses among.
- :mod:`rigspec.legs`: where the legs stand (on the gantry's carriage or fixed, as on
  the quadruped).

Frames (all of grainctl): the slope frame is ``u`` across (cm, left to right in the
camera's image), ``v`` downhill (cm, top to bottom), heights along the slope's normal,
origin at the uphill-left corner of the tank's grain surface. Gantry coordinates are mm
of the two linear axes.
"""
