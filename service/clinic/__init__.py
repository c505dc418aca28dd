"""Clinic scale: the certificate authority and router access control of the mTLS links, and the
PostgreSQL clinic store that every table replicates to (store-and-forward, exactly once)."""
