"""AFRG real cell drivers: a UR arm over RTDE and an ATI NetFT/Axia F/T sensor (``afrg robot-ur``)."""
