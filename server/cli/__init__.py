"""The ``pam-control`` command groups the server registers (entry points ``pam_control.commands``):
``serve``, ``rig``, ``runs``, ``presets``, ``commission``. The top of the server's layers."""
