"""Radio backends: the only place where serial ports, cflib and zenoh are touched."""
