"""omnipq.semi"""
