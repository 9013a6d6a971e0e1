"""The master in the cloud and the robot's light client: frames up, results down, over TCP."""
