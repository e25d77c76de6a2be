"""C sources of the generated estimator program (package data of `soc-hil export-c`)."""
