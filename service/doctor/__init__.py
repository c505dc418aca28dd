"""``gazetable doctor``: is this table ready? One row per check, each failing one saying what to do.

``report`` holds the rows; ``sensors`` turns what each sensor delivered into rows (size, format,
rate, drops, exposure, face, depth at the table); ``checks`` the rest (event box, Zenoh, model,
data directory, groups, clock, rig); ``live`` measures the sensors inside the running service
for ``GET /doctor``. The CLI side (opening the devices itself) is ``gazetable/cli/doctor_cmd.py``.
"""
