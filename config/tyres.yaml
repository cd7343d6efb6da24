# Pacejka Magic Formula coefficients per surface: thesis table 2.2 (eq. 2.13, dimensionless).
surfaces:
  dry:  {B: 10.0, C: 1.9, D: 1.0,  E: 0.97}
  wet:  {B: 9.0,  C: 2.3, D: 0.82, E: 1.0}
  snow: {B: 5.0,  C: 2.0, D: 0.3,  E: 1.0}
  ice:  {B: 4.0,  C: 2.0, D: 0.1,  E: 1.0}
