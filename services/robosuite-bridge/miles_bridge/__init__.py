"""miles-robosuite-bridge: robosuite's Panda served behind the miles.v1 robot contract."""
