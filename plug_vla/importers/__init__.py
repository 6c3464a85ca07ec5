"""Converters from other frameworks' saved policies into plug_vla policy directories."""
