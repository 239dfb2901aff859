"""Teaching-by-example food assembly appliance: imaging, teaching, matching, planning, the daemon."""
