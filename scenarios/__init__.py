"""Built-in scenario files (YAML), installed as package data."""
