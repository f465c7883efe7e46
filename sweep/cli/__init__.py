"""The ``sweep`` command: thin click commands over the library."""
