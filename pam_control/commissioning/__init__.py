"""Guided commissioning of a new rig: stage estimators, stage drivers and the sequence.

Modules, each importing only those before it:

``estimators``
    Pure functions on arrays of recorded ticks: link, sensor at rest, polarity and the valves'
    zero, dead time and gain, identification with the dead time as the input delay.
``drivers``
    One per-tick driver a stage (the ``update(y, ref)`` of a controller, so the one tick
    :func:`pam_control.loop.guarded_tick` runs it offline and live), with the window guard and
    an abort flag.
``sequence``
    The stages in order, the design and the verification, and :func:`run_commissioning`, which
    runs them offline against a plant and returns the result the CLI and the REST job report.
"""
