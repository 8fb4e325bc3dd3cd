"""pmjax."""
