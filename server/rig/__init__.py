"""The rig: the live plant factory, the UDP and serial links with their rules, the rig emulator,
and the rig profiles that commissioning saves."""
