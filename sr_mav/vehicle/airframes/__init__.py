"""Airframes as JSON data (``load_airframe`` reads them by name)."""
