"""Axisymmetric material point method, private to :mod:`jaxpen`.

One concept per module: ``state`` (the pytrees carried by the time loop), ``shapes``
(quadratic B-spline stencils with the axis mirror), ``grid`` (the radially graded grid of
``SimConfig(radial_grading=...)``), ``transfers`` (particle-to-grid and
grid-to-particle), ``transfer_schemes`` (the swappable velocity transfer of
``SimConfig(transfer=...)``: APIC, PICFLIP, FMPM), ``contact`` (the swappable body-soil contact
of ``SimConfig(contact=...)``) and ``step`` (the one pure step function,
:func:`jaxpen.mpm.step.step`).  Users call :func:`jaxpen.simulate`.

This package imports none of its modules: :mod:`jaxpen.config` imports the contact and the
transfer schemes for its defaults, and the state and the step import the configuration.
"""
