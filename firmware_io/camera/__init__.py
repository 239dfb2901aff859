"""Range camera interface and backends (simulated Ranger, replay)."""
