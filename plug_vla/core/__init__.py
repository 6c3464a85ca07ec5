"""The ground floor: the typed contracts between stages, the registries, config binding, atomic I/O.

Everything else stands on these; they import no component and nothing above them.
"""
