"""What the pages show, built from stored data: run summary, quality marks, coefficient
table, charts, the certificate and its PDF, the operator panel."""
