"""The control laws, one module per law, each with its forms side by side.

* :mod:`.position` — eq. (17)–(25): control force, thrust, r3d, s_d (with fallbacks and
  hysteresis), R_d, Ω_d and Ω̇_d (analytic or finite difference);
* :mod:`.attitude` — eq. (27)–(36): the finite-time attitude law, V_rot, Theorem 1's κ,
  the kinematic rate command;
* :mod:`.mixer` — eq. (44) and its priority saturation;
* :mod:`.lee` — the Lee–Leok–McClamroch baseline.

In each module: the reference form (the paper's equations on numpy arrays), the fast
scalar form (Python floats; ``Fast…``) where the controller-step target needs it, and the
batch kernel (N vehicles, structure of arrays; ``Batch…``) that the fleet
(:mod:`..fleet`) runs. Each fast form and batch kernel is tested equal to its reference
form (test/test_laws_*.py).
"""
