"""Model: scene encoders, MUE (map_head, uncertainty), UGPnP (motion, planning), families, losses, registry."""
