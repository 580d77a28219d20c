# A registration whose rival fits noise alone would explain is kept instead of refused
# (registration.nominal.rival_probability 0.999: only a rival that explains the swab at
# least as well as the best fit would refuse it). For comparison only: Table II's rows at the
# paper's settings (bench/table2.sh), whose point-to-point ICP to 2 500 downsampled vertices
# leaves the built-in phantom's swab with a rival fit 3.1 mm away at the tumor that our
# check refuses (probability 1.2e-3 against its 1e-3). The paper had no such check.
registration:
  nominal:
    rival_probability: 0.999
