"""The numerics the strategies stand on: discretization (3.3), LQR and terminal ingredients
(Assumptions 3.1, 4.2), interval arithmetic and certification, the Lipschitz constants and
bounds of Chapters 4 and 5, and the sample selection of Algorithm 4.1."""
