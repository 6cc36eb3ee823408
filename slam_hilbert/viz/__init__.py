"""Pictures and exports of a map: PNG renders, 3D slices, Foxglove MCAP, OctoMap trees."""
