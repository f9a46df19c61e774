"""Converters from other tools' capture layouts into scan archives."""
