"""Range imaging: encoder-synced acquisition, shadow repair, the isotropic system frame."""
