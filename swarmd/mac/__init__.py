"""Medium access and ranging protocols: pure, sans-I/O cores."""
