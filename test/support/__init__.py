"""Test-only code: references, fault generators and corpora that the installed package does not ship."""
