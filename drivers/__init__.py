"""The built-in drivers (installed as ``armcapd.drivers``); the contract is in ``base``."""
