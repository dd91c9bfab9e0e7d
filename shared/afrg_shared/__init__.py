"""AFRG common library (key expressions, messages, configuration, Zenoh session, runtime)."""
