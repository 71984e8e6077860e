"""envsim.render — pure render kernels: what each device's detector sees.

One module per instrument. Every kernel is a pure function of its inputs: the world's
geometry in the instrument's frame, the instrument's true parameters, and a seeded
``numpy.random.Generator`` for the noise. No I/O, no clock, no module state; the world
process calls them and ships the results over :mod:`envsim.wire`.

- :mod:`envsim.render.sunsensor` — the pinhole sun-sensor CCD: windowed (ROI) and full
  frames with photon, dark and read noise, and the truth sidecar.
- :mod:`envsim.render.camera` — the camera model the imaging sensors share: pinhole
  geometry and pose, PSF, photometry, the noise chain and ADC.
- :mod:`envsim.render.flashes` — the sun sensor's flash mode: other sails' LEDs, the sun's
  glare, sparse readout with exact noise-event statistics.
- :mod:`envsim.render.stereo` — the stereo rig's cameras: the asteroid (Lommel–Seeliger or
  Lambert, terminator from geometry), the sun, other sails' LEDs and films.
- :mod:`envsim.render.shutter` — the messenger's receive camera on a shutter bank, and the
  bit-level channel model that stands in for it at full rate.
"""
