"""Learning a site from its own recording: pseudo ground-truth poses, pairs, fine-tuning, a bundle."""
