"""pmtorch."""
