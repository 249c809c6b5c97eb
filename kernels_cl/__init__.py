"""OpenCL C sources of wvp's reference backend (loaded by wvp.cl through importlib.resources)."""
