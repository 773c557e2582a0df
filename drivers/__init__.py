"""Device interfaces, the address registry, the error tree and the real backends."""
