"""Backends behind one interface (`base.Backend`): MuJoCo simulation first, the A1 over UDP later."""
