"""The vocabulary the plant and the companion share: MAVLink message views, type_mask
semantics, attitude conversions, non-blocking links, vehicle profiles and scenarios."""
