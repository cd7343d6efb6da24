# ISO 8608 road profiles: thesis section 2.2 and table 2.1.
reference_frequency_cpm: 0.1        # n0, cycles/m
waviness: 2.0                       # w in eq. 2.12
min_frequency_cpm: 0.011            # lowest spatial frequency of the band (ISO 8608: 0.011)
max_frequency_cpm: 10.0             # highest spatial frequency (wavelength 0.1 m)
spacing_m: 0.02                     # distance between profile samples
length_m: 200.0                     # profile length (a 25 km/h ice stop covers ~60 m)
reference_psd_m3:                   # G_d(n0) per class, m^3
  A: 16.0e-6
  B: 64.0e-6
  C: 256.0e-6
  D: 1024.0e-6
  E: 4096.0e-6
  F: 16384.0e-6
