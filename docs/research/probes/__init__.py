"""Probes of issue 17 (learning redesign): patched onto the landed ANQ, run through the RL Zoo. Not project API."""
