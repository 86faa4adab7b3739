"""Knee MRI -> subject-specific bone and cartilage meshes (paper section 2.1)."""
