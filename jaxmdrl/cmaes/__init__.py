"""jaxmdrl.cmaes"""
