"""Experiments on the laws (console scripts qgc-doa, qgc-compare, qgc-robustness): the
domain-of-attraction study, the side-by-side comparison with the Lee baseline, the
robustness matrix, and the Lee gains matched to the finite-time law's peak torque."""
