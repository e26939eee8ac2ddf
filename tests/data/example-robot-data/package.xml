<?xml version="1.0"?>
<!-- Stand-in for the example-robot-data package root, so package://example-robot-data/... resolves. -->
<package format="3">
  <name>example-robot-data</name>
  <license>BSD-3-Clause</license>
  <license>Apache-2.0</license>
</package>
