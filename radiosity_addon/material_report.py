"""UI: what the bake cannot follow in the scene's materials, one line per material.

Properties > Render > Radiosity Bake > *Materials* lists the lines of the last export (bake) of
the scene, or of **Check Materials**, which reads the materials of every included object the way
a bake's export does (images included) without baking. The same lines are the bake's report
(status bar / Info editor) and the batch log (``radiosity [file]: Material '...': ...``).
"""

from __future__ import annotations

import bpy

from . import export

_MAX_LINES = 40


def material_lines(scene):
    """Report lines about materials from the last export of ``scene`` (list of str)."""
    return list(export.LAST_MATERIAL_REPORT.get(scene.name_full, ()))


class RADIOSITY_OT_check_materials(bpy.types.Operator):
    """Read the materials of every included object as a bake would and list what it cannot
    follow (textures through unsupported nodes, normal maps it does not use, missing UV maps)"""

    bl_idname = "radiosity.check_materials"
    bl_label = "Check Materials"
    bl_options = {'REGISTER'}

    def execute(self, context):
        lines = export.check_materials(context)
        for line in lines:
            self.report({'INFO'}, line)
        if not lines:
            self.report({'INFO'}, "Materials: the bake follows every material of the included objects")
        return {'FINISHED'}


class RADIOSITY_PT_bake_materials(bpy.types.Panel):
    bl_label = "Materials"
    bl_space_type = 'PROPERTIES'
    bl_region_type = 'WINDOW'
    bl_context = "render"
    bl_parent_id = "RADIOSITY_PT_bake"
    bl_options = {'DEFAULT_CLOSED'}

    def draw(self, context):
        layout = self.layout
        layout.operator("radiosity.check_materials", icon='MATERIAL')
        lines = material_lines(context.scene)
        if not lines:
            layout.label(text="No material problems reported (bake or Check Materials to list them)")
            return
        col = layout.column(align=True)
        for line in lines[:_MAX_LINES]:
            col.label(text=line, icon='INFO')
        if len(lines) > _MAX_LINES:
            col.label(text=f"... and {len(lines) - _MAX_LINES} more (in the bake's report)")


classes = (RADIOSITY_OT_check_materials, RADIOSITY_PT_bake_materials)


def register():
    for cls in classes:
        bpy.utils.register_class(cls)


def unregister():
    for cls in reversed(classes):
        bpy.utils.unregister_class(cls)
