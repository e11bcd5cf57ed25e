<?xml version="1.0" encoding="utf-8"?>
<!-- Test fixture in the Raytrix RayCalibData 1.0 layout for an R12-class camera (4080 x 3068 px,
     micro-image pitch 23.31 px, rotation 1.5e-5 rad, lattice rows along x). Written for the
     plenodepth tests: offset, depth ranges and tcp are plausible made-up values, not a vendor file. -->
<RayCalibData version="1.0">
  <offset units="pix">
    <x>-3.417200000000</x>
    <y>6.084100000000</y>
  </offset>
  <diameter units="pix">23.310000000000</diameter>
  <rotation units="rad">0.000015000000</rotation>
  <lens_border units="pix">1.000000000000</lens_border>
  <tcp units="virtual_depth">2.000000000000</tcp>
  <lens_base_x units="lens">
    <x>1.000000000000</x>
    <y>0.000000000000</y>
  </lens_base_x>
  <lens_base_y units="lens">
    <x>0.500000000000</x>
    <y>-0.866025403784</y>
  </lens_base_y>
  <sub_grid_base units="lens">
    <x>3.000000000000</x>
    <y>1.732050807569</y>
  </sub_grid_base>
  <distortion type="radial">
    <function>constant</function>
    <parameter count="0">0</parameter>
    <offset units="pix">
      <x>0.000000000000</x>
      <y>0.000000000000</y>
    </offset>
  </distortion>
  <lens_type id="0">
    <offset units="lens">
      <x>0.000000000000</x>
      <y>0.000000000000</y>
    </offset>
    <depth_range units="virtual_depth">
      <min>1.800000000000</min>
      <max>3.200000000000</max>
    </depth_range>
  </lens_type>
  <lens_type id="1">
    <offset units="lens">
      <x>1.000000000000</x>
      <y>0.000000000000</y>
    </offset>
    <depth_range units="virtual_depth">
      <min>2.400000000000</min>
      <max>4.500000000000</max>
    </depth_range>
  </lens_type>
  <lens_type id="2">
    <offset units="lens">
      <x>-1.000000000000</x>
      <y>0.000000000000</y>
    </offset>
    <depth_range units="virtual_depth">
      <min>2.000000000000</min>
      <max>3.800000000000</max>
    </depth_range>
  </lens_type>
</RayCalibData>
