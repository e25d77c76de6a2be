"""The plant: the paper's 48 V pack and the vehicle that drives it.

``cell_model`` (the LG HG2 cell: OCV, R0, 2 RC, hysteresis, thermal node), ``pack`` (the 14s11p
pack of that cell at equal I/Q), ``identify`` (raw tests -> cell model; ``derive_tables`` holds
the shared readers of the characterisation tests), ``validate`` (``soc-hil validate-plant``:
the plant against a measured file), ``cycles`` (shipped drive cycles), ``vehicle`` (road load +
energy management), ``sensor`` (current-sensor error), ``datasets`` (train / test_a / test_b),
``live`` (one cycle on demand), ``cli`` (``soc-hil datasets``); ``peer`` publishes a run.
"""
