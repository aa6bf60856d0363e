"""CANopen CiA 301/402 on python-can: the master side for many drives, and a simulated drive. Knows nothing of ropes."""
