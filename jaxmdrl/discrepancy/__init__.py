"""jaxmdrl.discrepancy"""
