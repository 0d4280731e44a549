"""omnipq.distributed"""
