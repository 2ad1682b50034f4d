"""Register maps and scaling of the sensor chips: pure functions from raw counts to SI units."""
