"""LightningModules that train the forecasters."""
