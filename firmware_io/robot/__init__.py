"""Robot controller link: line framing (protocol), serial host side (link), robot interface (base)."""
