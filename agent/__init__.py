"""optocool: learn feedback controllers that cool many mechanical modes, through an FMI plant."""
__version__ = "0.1.0"
