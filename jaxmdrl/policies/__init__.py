"""jaxmdrl.policies"""
