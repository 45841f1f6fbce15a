"""Examples that use funnel-arm from the outside (``funnel-arm evaluate --policy examples.my_controller:make``)."""
