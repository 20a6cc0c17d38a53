"""What lives on disk: dataset entries (synthetic and imported recordings), preprocessing, and stored results."""
