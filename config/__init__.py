"""The shipped configs (TOML), installed with the package as ``armcapd.configs``."""
