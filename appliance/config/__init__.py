"""Cell and product profiles: strict, typed TOML configuration."""
