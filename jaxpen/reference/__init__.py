"""The verification references the MPM solver is checked against, both for any soil model:

* :mod:`~jaxpen.reference.analytic` (also ``jaxpen.analytic``): the analytic relations: the
  exact uniaxial-strain piston shock, the wave-speed bound that sizes every explicit time step,
  the paper's quasi-steady force and the cone's drag coefficient;
* :mod:`~jaxpen.reference.column` (also ``jaxpen.column``): the 1D Lagrangian column (planar,
  cylindrical, spherical), checked itself against the exact shock.
"""
