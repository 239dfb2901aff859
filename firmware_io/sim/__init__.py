"""The simulated cell: belt, food items, camera optics, encoder node. Never imported by appliance/."""
