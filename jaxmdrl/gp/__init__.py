"""jaxmdrl.gp"""
