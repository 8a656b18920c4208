"""jaxmdrl.qd"""
