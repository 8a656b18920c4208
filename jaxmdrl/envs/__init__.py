"""jaxmdrl.envs"""
